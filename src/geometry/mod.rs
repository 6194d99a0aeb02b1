//! Geometry shared by the simulator, the front end and the estimator: camera models and SO(3).

pub mod camera;
pub mod epipolar;
pub mod rays;
pub mod so3;
pub mod two_view;

pub use camera::Camera;
