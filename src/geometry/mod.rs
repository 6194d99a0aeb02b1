//! Geometry shared by the simulator, the front end and the estimator: camera models.

pub mod camera;

pub use camera::Camera;
