//! Where the time of a run goes: each process records spans (a named stage of one frame, or
//! the time it waited for input) with [`Profiler`], adds its own CPU time at exit and writes
//! one profile file; [`summary`] turns the profiles of a run into CPU per frame per service
//! and stage, waiting, end-to-end latency, and a Chrome trace JSON ([`trace`]) that opens in
//! Perfetto (ui.perfetto.dev) or `chrome://tracing`.
//!
//! Profiling is on when the environment variable [`PROFILE_DIR_ENV`] names a directory (the
//! launcher sets it for the processes it starts); otherwise [`Profiler`] records nothing.
//! Timing is diagnostics only: it never changes what a service computes or publishes.

pub mod profiler;
pub mod summary;
pub mod trace;

pub use profiler::{PROFILE_DIR_ENV, Profile, Profiler, SpanRecord, process_cpu_seconds};
pub use summary::{RunProfile, ServiceProfile, StageTime, read_profiles};
