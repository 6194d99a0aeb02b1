//! The rig's frames out of its devices' decoded buffers, as the rig's plan says: a mono
//! camera's as they come, a side-by-side image split in two, a Y8I pair, or two devices' frames
//! paired by time ([`StereoPairer`]).

use image::GrayImage;

use super::CameraError;
use super::pairing::{Side, StereoPairer};
use super::pixel::{Decoded, split_sbs};
use super::url::Layout;
use crate::types::TimestampNs;

/// One frame of the rig: cam0, and cam1 when stereo, on our clock.
#[derive(Debug, Clone)]
pub struct LiveFrame {
    pub t_ns: TimestampNs,
    pub cam0: GrayImage,
    pub cam1: Option<GrayImage>,
}

/// How the devices of a rig make its cameras.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Plan {
    Mono,
    /// One device gives both cameras (side by side or Y8I).
    OneDevice,
    TwoDevices,
}

/// One decoded buffer on its way to the assembler.
pub(super) struct Captured {
    pub device: usize,
    pub layout: Layout,
    pub t_ns: TimestampNs,
    pub image: Decoded,
}

/// Turns decoded buffers into rig frames as the plan says.
pub(super) fn assemble(
    plan: Plan,
    pairer: &mut StereoPairer<GrayImage>,
    c: Captured,
) -> Result<Vec<LiveFrame>, CameraError> {
    let frame = |cam0, cam1| LiveFrame {
        t_ns: c.t_ns,
        cam0,
        cam1,
    };
    Ok(match (plan, c.image) {
        (Plan::Mono, Decoded::One(img)) => vec![frame(img, None)],
        (Plan::OneDevice, Decoded::Pair(l, r)) => vec![frame(l, Some(r))],
        (Plan::OneDevice, Decoded::One(img)) if c.layout == Layout::Sbs => {
            let (l, r) = split_sbs(&img)?;
            vec![frame(l, Some(r))]
        }
        (Plan::TwoDevices, Decoded::One(img)) => {
            let side = if c.device == 0 {
                Side::Left
            } else {
                Side::Right
            };
            pairer
                .push(side, c.t_ns, img)
                .into_iter()
                .map(|(t, l, r)| LiveFrame {
                    t_ns: t,
                    cam0: l,
                    cam1: Some(r),
                })
                .collect()
        }
        (_, Decoded::Pair(..)) => {
            return Err(CameraError::Frame(
                "a Y8I device must be the only camera".into(),
            ));
        }
        (_, Decoded::One(_)) => {
            return Err(CameraError::Frame(
                "a stereo device gave one image (expected layout=sbs or Y8I)".into(),
            ));
        }
    })
}
