//! Ingest from recorded data: EuRoC ASL folders (reader, writer, sensor.yaml), trajectories
//! (TUM and EuRoC ground-truth CSV) and the time-ordered player that replays a sequence.

pub mod csv_rows;
pub mod error;
pub mod euroc;
pub mod euroc_writer;
pub mod fixture;
pub mod kalibr;
pub mod player;
pub mod sensor_yaml;
pub mod timestamp;
pub mod trajectory;

pub use error::DatasetError;
pub use euroc::{CameraStream, EurocSequence, ImageRow, ReadOptions, StereoPair};
pub use euroc_writer::EurocWriter;
pub use player::{Event, Player, PlayerOptions};
pub use trajectory::{GroundTruthState, Trajectory};
