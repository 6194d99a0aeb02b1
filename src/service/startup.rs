//! Start-up: the checks a configuration must pass before anything runs (each refusal a
//! [`ServiceError`] naming the key or the fix), then the sequence, its calibration, the
//! cameras, the estimator, the detector with its range source (`[source] depth` live, depth0,
//! stereo) and the link, opened in that order. Everything that can fail before
//! READY=1 fails here; once running, problems are logged, not fatal.

use std::path::PathBuf;
use std::sync::Arc;

use nalgebra::Isometry3;

use super::depth::{LiveDepth, TargetDepth};
use super::error::ServiceError;
use super::odometry::Odometry;
use crate::calib::CameraCalibration;
use crate::camera::Rig;
use crate::config::{Config, ImuSourceKind, OdometryKind, SourceKind};
use crate::dataset::EurocSequence;
use crate::dataset::kalibr::CalibrationOverride;
use crate::detector::{Detector, DetectorOptions};
use crate::link::Link;
use crate::target::DepthStream;

/// Everything a run needs, opened and checked.
pub(super) struct Opened {
    /// The source folder (or the first camera URL), for logs.
    pub root: PathBuf,
    /// `[source] kind = "camera"`: the opened live cameras (formats negotiated, sizes checked).
    pub rig: Option<Rig>,
    pub seq: EurocSequence,
    pub cam0: CameraCalibration,
    /// cam1's calibration when stereo is on.
    pub cam1: Option<CameraCalibration>,
    /// Stereo on (`[frontend] stereo`) and possible (cam1 and stereo pairs in the folder).
    pub stereo: bool,
    /// `[source] imu = "mavlink"`: the IMU comes from PX4, frames replay live on our clock.
    pub live_imu: bool,
    pub odometry: Box<dyn Odometry>,
    /// The detector and where its ranges come from (live depth, the folder's depth0, stereo),
    /// when `[target] model`.
    pub detector: Option<(Detector, TargetDepth)>,
    pub link: Option<Arc<Link>>,
    /// `[mavlink] t_flu_imu`: the IMU body in PX4's FLU body.
    pub t_flu_imu: Isometry3<f64>,
}

/// Checks `cfg`'s combinations, opens the source folder, makes the estimator from it, loads
/// the detector and opens the link.
pub(super) fn open(
    cfg: &Config,
    make_odometry: impl FnOnce(&EurocSequence) -> Result<Box<dyn Odometry>, ServiceError>,
) -> Result<Opened, ServiceError> {
    if cfg.follow.enabled && cfg.target.model.as_os_str().is_empty() {
        return Err(ServiceError::FollowWithoutModel);
    }
    if cfg.follow.enabled && cfg.mavlink.url.is_empty() {
        return Err(ServiceError::FollowWithoutLink);
    }
    let live_imu = cfg.source.imu == ImuSourceKind::Mavlink;
    if live_imu {
        if cfg.mavlink.url.is_empty() {
            return Err(ServiceError::MavlinkImuWithoutLink);
        }
        if cfg.source.speed != 1.0 {
            return Err(ServiceError::LiveSpeed(cfg.source.speed));
        }
        if cfg.service.odometry == OdometryKind::GroundTruth {
            return Err(ServiceError::LiveGroundTruth);
        }
    }
    let live_cameras = cfg.source.kind == SourceKind::Camera;
    if live_cameras && !live_imu {
        return Err(ServiceError::CameraWithoutMavlinkImu);
    }
    let (root, seq) = open_sequence(cfg, live_cameras)?;
    let cam0 = seq
        .cam0
        .as_ref()
        .ok_or_else(|| ServiceError::MissingStream(root.clone(), "cam0"))?
        .calib
        .clone();
    if seq.imu.is_none() && !live_imu {
        return Err(ServiceError::MissingStream(root.clone(), "imu0"));
    }
    // One opener for the cameras and the depth stream: a `gst:` base time is each pipeline's.
    let base = Some(cfg.source.replay_start_mono_ns).filter(|&t| t > 0);
    let opener = crate::camera::opener(base);
    let rig = if live_cameras {
        let cam1 = seq.cam1.as_ref().map(|c| &c.calib);
        let urls = cfg.source.camera_urls()?;
        Some(Rig::open(
            &urls,
            &cam0,
            cam1,
            opener.clone(),
            cfg.source.rig_options(),
        )?)
    } else {
        None
    };
    let stereo = match &rig {
        Some(r) => cfg.frontend.stereo && r.stereo(),
        None => cfg.frontend.stereo && seq.cam1.is_some() && !seq.stereo_pairs.is_empty(),
    };
    let cam1 = seq
        .cam1
        .as_ref()
        .filter(|_| stereo)
        .map(|c| c.calib.clone());
    let odometry = make_odometry(&seq)?;
    match odometry.start_warning() {
        Some(w) => tracing::warn!("estimator: {}: {w}", odometry.name()),
        None => tracing::info!("estimator: {}", odometry.name()),
    }
    let live_depth = !cfg.source.depth.is_empty();
    if live_depth && !(live_cameras || live_imu) {
        return Err(ServiceError::DepthWithoutLiveFrames);
    }
    let detector = if cfg.target.model.as_os_str().is_empty() {
        if live_depth {
            tracing::warn!(
                "[source] depth = {:?} ranges the target only: without [target] model it is not opened",
                cfg.source.depth
            );
        }
        None
    } else {
        let live = live_depth
            .then(|| LiveDepth::open(cfg, &cam0, opener))
            .transpose()?;
        Some(open_detector(cfg, &root, stereo, &cam0, live)?)
    };
    let link = open_link(cfg)?;
    let t_flu_imu = cfg.mounting().expect("validated with the config");
    Ok(Opened {
        root,
        rig,
        seq,
        cam0,
        cam1,
        stereo,
        live_imu,
        odometry,
        detector,
        link,
        t_flu_imu,
    })
}

/// The sequence the run's calibration comes from, with `[calibration]` (the CLI's --camchain /
/// --imu-yaml land there) applied: Kalibr's figures replace the folder's, and the camchain's
/// time shift is already the estimator's time offset. Live cameras take it from `[source] path`
/// when set (a recorded folder's sensor.yaml), else from the Kalibr files alone.
fn open_sequence(
    cfg: &Config,
    live_cameras: bool,
) -> Result<(PathBuf, EurocSequence), ServiceError> {
    let cal = &cfg.calibration;
    let imported = CalibrationOverride::read(cal.camchain.as_deref(), cal.imu.as_deref())?;
    if live_cameras && cfg.source.path.as_os_str().is_empty() {
        let root = PathBuf::from(cfg.source.cameras.join(" + "));
        let urls = cfg.source.camera_urls()?;
        let rate = urls.iter().find_map(|u| u.fps).unwrap_or(20.0);
        let seq = imported.calibration_sequence(&root, rate)?;
        return Ok((root, seq));
    }
    if cfg.source.path.as_os_str().is_empty() {
        return Err(ServiceError::NoSource);
    }
    let root = cfg.source.path.clone();
    let mut seq = EurocSequence::open(&root, &cfg.read_options())?;
    imported.apply(&mut seq)?;
    Ok((root, seq))
}

/// `[target] model` and its range source: the live depth stream when opened, else the
/// folder's depth0 stream, else stereo (with neither depth nor stereo, detections cannot be
/// localised: said once here).
fn open_detector(
    cfg: &Config,
    root: &std::path::Path,
    stereo: bool,
    cam0: &CameraCalibration,
    live: Option<LiveDepth>,
) -> Result<(Detector, TargetDepth), ServiceError> {
    let opts = DetectorOptions {
        threads: cfg.target.detector_threads,
        ..DetectorOptions::default()
    };
    let d = Detector::from_file(&cfg.target.model, opts).map_err(|err| ServiceError::Detector {
        path: cfg.target.model.clone(),
        err,
    })?;
    if let Some(live) = live {
        if root.join("mav0/depth0").is_dir() {
            tracing::info!(
                "{}: its depth0 stream is not read: [source] depth is live",
                root.display()
            );
        }
        return Ok((d, TargetDepth::Live(Box::new(live))));
    }
    let depth = DepthStream::open(root)?
        .map(|d| d.for_cam0(cam0))
        .transpose()?;
    if depth.is_none() {
        if stereo {
            tracing::info!(
                "{}: no depth0 stream; the target's range comes from stereo matches in its box",
                root.display()
            );
        } else {
            tracing::warn!(
                "{}: no depth0 stream and no stereo; detections cannot be localised",
                root.display()
            );
        }
    }
    Ok((d, depth.map_or(TargetDepth::Stereo, TargetDepth::Folder)))
}

/// `[mavlink] url`, or None (estimates then go nowhere).
fn open_link(cfg: &Config) -> Result<Option<Arc<Link>>, ServiceError> {
    if cfg.mavlink.url.is_empty() {
        tracing::info!("no [mavlink] url: estimates are not sent anywhere");
        return Ok(None);
    }
    let o = cfg.mavlink.link_options();
    let l = Link::open_with(&cfg.mavlink.url, &o)?;
    let signing = match &o.signing {
        None => {
            "unsigned (whoever can reach the link can inject MAVLink: see [mavlink] signing_key)"
                .to_string()
        }
        Some(s) if s.required => format!("signed (link id {}), unsigned refused", s.link_id),
        Some(s) => format!("signed (link id {}), unsigned accepted", s.link_id),
    };
    tracing::info!(
        "MAVLink on {} as system {} component {}, {signing}",
        l.url(),
        o.system_id,
        o.component_id
    );
    Ok(Some(Arc::new(l)))
}
