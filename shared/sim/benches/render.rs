//! Rendering benchmark (filled in with the renderer).

fn main() {}
