//! NF-DeepSDF shape model (paper sections IV and V-A).
//!
//! * [`decoder`]: F_theta(x, z), 8 FC layers, 16-d code, input re-injected at layer 4, tanh
//!   output; batched forward with analytic ds/dx and ds/dz.
//! * [`flow`]: the Gaussianization flow G_phi, w -> z and z -> w, dz/dw, log-density.
//!
//! Architecture invariant: a pure, deterministic library; no IPC, no wall clock in results.

// Index loops mirror the equations in the numeric kernels; iterator rewrites obscure them.
#![allow(clippy::needless_range_loop)]

pub mod bench;
pub mod cli;
pub mod data;
pub mod decoder;
pub mod flow;
pub mod gemm;
pub mod normal;
pub mod train;

pub use decoder::{CODE_DIM, Decoder, DecoderGrads, Workspace};
pub use flow::Flow;
pub mod fit;
pub mod mesh;
pub mod model;

pub use fit::{FitOptions, FitResult, Fitter, GnStep, Similarity};
pub use model::{ModelConfig, ModelKind, ShapeModel};
