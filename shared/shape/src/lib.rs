//! NF-DeepSDF shape model (paper sections IV and V-A).
//!
//! * [`decoder`]: F_theta(x, z), 8 FC layers, 16-d code, input re-injected at layer 4, tanh
//!   output; batched forward with analytic ds/dx and ds/dz.
//! * [`flow`]: the Gaussianization flow G_phi, w -> z and z -> w, dz/dw, log-density.
//! * [`fit`]: Gauss-Newton / Adam fitting of a code (and a 7-DoF pose) to points.
//! * [`object`]: [`fit_object`], fitting one object of the SLAM map from points, views
//!   (masks, depths) and an initial pose, in named configurations.
//! * [`rays`], [`render`], [`objective`], [`solve`]: the multi-frame objective (surface,
//!   mask and depth terms, priors), its analytic Jacobians and its minimisers.
//!
//! Architecture invariant: a pure, deterministic library; no IPC, no wall clock in results.

// Index loops mirror the equations in the numeric kernels; iterator rewrites obscure them.
#![allow(clippy::needless_range_loop)]

pub mod bench;
pub mod bench_views;
pub mod cli;
pub mod data;
pub mod decoder;
pub mod flow;
pub mod gemm;
pub mod linalg;
pub mod normal;
pub mod train;

pub use decoder::{CODE_DIM, Decoder, DecoderGrads, Workspace};
pub use flow::Flow;
pub mod fit;
pub mod mesh;
pub mod model;
pub mod object;
pub mod objective;
pub mod pointcloud;
pub mod pose;
pub mod rays;
pub mod render;
pub mod solve;

pub use fit::{FitOptions, FitResult, Fitter, GnStep};
pub use model::{ModelConfig, ModelKind, ShapeModel};
pub use object::{
    Config, InvalidInput, ObjectFit, ObjectFitOptions, ObjectFitter, ObjectProblem, View,
    fit_object,
};
pub use pose::Similarity;
