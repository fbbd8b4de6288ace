//! Recording: MCAP files of hosted simulations and what reads them back.
//!
//! - [`writer`]: the recorder thread and the per-simulation [`Recording`] handle (implements
//!   the hosting room's [`crate::hosting::RecordSink`]); the file layout, the Foxglove scene.
//! - [`reader`]: a session file read back, whole or as a streaming [`reader::Cursor`];
//!   `usmd recover` for a file a crash left without summary.
//! - [`scene`]: the robot as Foxglove draws it (shared with the Foxglove live server).
//! - [`resim`]: re-simulation of a recorded session from its commands, checked against its
//!   states.
//!
//! Owns the files; knows nothing of Zenoh, HTTP, the scheduler or the registry. Replays
//! (publishing a file on Zenoh) are `crate::replay`, built on [`reader`].

pub mod reader;
pub mod resim;
pub mod scene;
pub mod writer;

pub use writer::{
    scrub_path, utc_stamp, RecordError, Recorder, Recording, RecordingLimits, SessionFile, SessionInfo, Topic,
};
