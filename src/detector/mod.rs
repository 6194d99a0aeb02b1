//! The object detector: a pure-Rust CPU inference engine for ONNX models (YOLOv5 exports) and the
//! YOLOv5 pre- and post-processing around it.
//!
//! Pipeline: [`onnx`] decodes the protobuf, [`plan`] folds the shape arithmetic to constants,
//! infers every shape for one fixed input size, fuses Conv + activation and assigns reusable
//! buffers, [`engine`] runs the plan with the [`kernels`] (im2col + SIMD GEMM convolution), and
//! [`yolo`] letterboxes images and turns the raw head output into boxes (confidence, NMS).
//! Planning happens once; inference allocates nothing after the first run.

pub mod activation;
pub mod arch_spec;
pub mod engine;
pub mod gpu_engine;
pub mod graph_builder;
pub mod ir;
pub mod kernels;
/// Compiled only where AVX-512 is stable in the compiler (cfg `rpeod_avx512`, see build.rs).
#[cfg(all(target_arch = "x86_64", rpeod_avx512))]
#[clippy::msrv = "1.89"]
pub mod microkernel;
#[cfg(target_arch = "x86_64")]
pub mod microkernel_avx2;
pub mod onnx;
pub mod plan;
pub mod tensor;
pub mod yolo;
pub mod yolov5_neck;
pub mod yznet;

pub use engine::Engine;
pub use plan::{Plan, PlanOptions};
pub use yolo::{Detection, Detector, DetectorOptions};

/// Everything that can go wrong loading a model or running the detector.
#[derive(Debug, thiserror::Error)]
pub enum DetectorError {
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {reason}")]
    Onnx { path: String, reason: String },
    #[error("tensor `{name}`: {reason}")]
    Tensor { name: String, reason: String },
    #[error("node {node}: unsupported operator (the CPU engine implements {supported})")]
    UnsupportedOp { node: String, supported: String },
    #[error("node {node}: {reason}")]
    Node { node: String, reason: String },
    #[error("model: {0}")]
    Model(String),
    #[error("image {path}: {reason}")]
    Image { path: String, reason: String },
    #[error("architecture spec {origin}: {reason}")]
    Spec { origin: String, reason: String },
    #[error("weights {origin}: {reason}")]
    Weights { origin: String, reason: String },
    #[error(transparent)]
    Gpu(#[from] crate::gpu::GpuError),
}
