//! The feature manager: one call per (stereo) frame tracks the previous frame's features into the
//! new cam0 image (with a forward-backward check and RANSAC), tops the set up with new corners,
//! matches every cam0 feature into cam1 (back-checked, gated by the calibrated epipolar
//! geometry, and dropped where the match is ambiguous along the epipolar line), and reports stable ids with undistorted coordinates and velocities.
//!
//! Buffers (pyramids, id lists, output) live in the tracker and are reused: after the first frame
//! a call does not allocate except when the feature count grows.

use nalgebra::{Matrix3, Vector2};
use rayon::prelude::*;

use super::affine;
use super::gpu_frame::{GpuFrameInput, GpuFrameOutput, GpuFrontend, GpuTiming};
use super::gpu_klt::KltResult;
use super::klt::{self, KltParams};
use super::pyramid::{Level, Pyramid};
use super::ransac::{fundamental_inliers, sampson_sq};
use super::shi_tomasi::{DetectParams, Detector};
use super::stereo_check;
use crate::calib::CameraCalibration;
use crate::geometry::Camera;
use crate::gpu::{GpuContext, GpuError};
use crate::measurement::{FeatureObs, FrameFeatures};
use crate::types::TimestampNs;

/// Why a frame was refused.
#[derive(Debug, Clone, thiserror::Error)]
pub enum FrontendError {
    #[error("GPU front end: {0}")]
    Gpu(#[from] GpuError),
    #[error("cam{cam} image has {got} pixels, the calibration says {want}")]
    ImageSize { cam: u8, got: usize, want: usize },
    #[error("frame at {t_ns} ns does not follow the previous frame at {prev_ns} ns")]
    TimeOrder {
        t_ns: TimestampNs,
        prev_ns: TimestampNs,
    },
}

/// Front-end settings (the `[frontend]` config section maps onto these).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrackerParams {
    /// Features kept per camera.
    pub max_features: usize,
    pub detect: DetectParams,
    pub klt: KltParams,
    /// Forward-backward check: the back-tracked point must land within this of the start, px.
    pub fb_threshold_px: f32,
    /// RANSAC Sampson threshold, px (0 disables RANSAC).
    pub ransac_threshold_px: f64,
    pub ransac_iterations: usize,
    /// Stereo matches farther than this from their epipolar line are rejected, px.
    pub epipolar_threshold_px: f64,
    /// Match features into cam1.
    pub stereo: bool,
    /// Drop stereo matches that have a look-alike along the epipolar line (repeated texture,
    /// see [`stereo_check`]).
    pub reject_ambiguous_stereo: bool,
    /// Drift correction (see [`affine`]): each frame-to-frame track is refined by aligning
    /// the feature's anchor patch with an affine warp; when that fails or moves the feature
    /// farther than this, px, the anchor is renewed from the current frame. 0 disables it.
    pub anchor_max_px: f32,
}

impl Default for TrackerParams {
    fn default() -> Self {
        TrackerParams {
            max_features: 150,
            detect: DetectParams::default(),
            klt: KltParams::default(),
            fb_threshold_px: 0.5,
            ransac_threshold_px: 1.0,
            ransac_iterations: 100,
            epipolar_threshold_px: 2.0,
            stereo: true,
            reject_ambiguous_stereo: true,
            anchor_max_px: 1.0,
        }
    }
}

/// A cam1 match: its pixel and its undistorted normalised coordinates.
type StereoMatch = ((f32, f32), (f64, f64));

/// The feature manager.
pub struct Tracker {
    params: TrackerParams,
    cams: Vec<Camera>,
    /// Epipolar matrix of (cam0 -> cam1) in normalised coordinates: x1^T E x0 = 0.
    essential_01: Option<Matrix3<f64>>,
    prev: Pyramid,
    cur: Pyramid,
    right: Pyramid,
    detector: Detector,
    /// The current features, and the set being built for the next frame (swapped each frame).
    feats: FeatureSet,
    next: FeatureSet,
    next_id: u64,
    prev_t: Option<TimestampNs>,
    frame_index: u64,
    // Scratch, reused every frame.
    tracked: Vec<Option<(f32, f32)>>,
    keep: Vec<usize>,
    kept_prev: Vec<(f64, f64)>,
    kept_cur: Vec<(f64, f64)>,
    new_pts: Vec<(f32, f32)>,
    inliers: Vec<bool>,
    right_pts: Vec<Option<(f32, f32)>>,
    right_new: Vec<Option<(f32, f32)>>,
    /// Per feature of the frame: its stereo match (pixel, normalised) once it passed the checks.
    right_checked: Vec<Option<StereoMatch>>,
    /// Stereo matches of the temporally tracked points, per previous feature (CPU path).
    right_tracked: Vec<Option<(f32, f32)>>,
    /// For each tracked entry of `next`, its index in `feats` (the GPU's stereo results are
    /// per previous feature).
    next_src: Vec<usize>,
    /// The GPU front end when the tracker runs with the GPU backend.
    gpu: Option<Box<GpuTracking>>,
    anchors: AnchorStore,
    aligned: Vec<Option<affine::Aligned>>,
    /// Per previous feature: how far the drift correction moved its tracked position.
    shift: Vec<(f32, f32)>,
    carried: Vec<bool>,
}

/// The front end on the GPU: the device, the resident stages and their last results.
pub struct GpuTracking {
    ctx: GpuContext,
    front: GpuFrontend,
    out: GpuFrameOutput,
    warned_overflow: bool,
}

/// Whether the back-tracked point of `r` lands within the threshold of `p`: the tracked point.
fn back_checked(p: (f32, f32), r: &KltResult, max_d2: f32) -> Option<(f32, f32)> {
    match (r.fwd, r.back) {
        (Some(q), Some(b)) if (b.0 - p.0).powi(2) + (b.1 - p.1).powi(2) <= max_d2 => Some(q),
        _ => None,
    }
}

/// Tracks `pts` from `a` into `b` with a forward-backward check on all CPU cores; `out[i]` is
/// the tracked point or None.
fn track_with_back_check(
    a: &Pyramid,
    b: &Pyramid,
    pts: &[(f32, f32)],
    params: &TrackerParams,
    out: &mut Vec<Option<(f32, f32)>>,
) {
    let max_d2 = params.fb_threshold_px * params.fb_threshold_px;
    let close =
        |p: (f32, f32), back: (f32, f32)| (back.0 - p.0).powi(2) + (back.1 - p.1).powi(2) <= max_d2;
    out.clear();
    out.resize(pts.len(), None);
    pts.par_iter()
        .zip(out.par_iter_mut())
        .for_each(|(&p, slot)| {
            let Some(q) = klt::track(a, b, p, p, &params.klt) else {
                return;
            };
            let Some(back) = klt::track(b, a, q, p, &params.klt) else {
                return;
            };
            if close(p, back) {
                *slot = Some(q);
            }
        });
}

/// [`track_with_back_check`] over optional points: `out[i]` is None where `pts[i]` is.
fn track_some_with_back_check(
    a: &Pyramid,
    b: &Pyramid,
    pts: &[Option<(f32, f32)>],
    params: &TrackerParams,
    out: &mut Vec<Option<(f32, f32)>>,
) {
    let max_d2 = params.fb_threshold_px * params.fb_threshold_px;
    out.clear();
    out.resize(pts.len(), None);
    pts.par_iter()
        .zip(out.par_iter_mut())
        .for_each(|(p, slot)| {
            let Some(p) = *p else { return };
            let Some(q) = klt::track(a, b, p, p, &params.klt) else {
                return;
            };
            let Some(back) = klt::track(b, a, q, p, &params.klt) else {
                return;
            };
            if (back.0 - p.0).powi(2) + (back.1 - p.1).powi(2) <= max_d2 {
                *slot = Some(q);
            }
        });
}

/// Features of one frame, column-wise.
#[derive(Debug, Default)]
struct FeatureSet {
    ids: Vec<u64>,
    pts: Vec<(f32, f32)>,
    norm: Vec<(f64, f64)>,
    lens: Vec<u32>,
    vel: Vec<(f64, f64)>,
    /// Anchor patch slot in [`AnchorStore`] (or [`NO_ANCHOR`]) and the anchor's current warp.
    slots: Vec<u32>,
    warps: Vec<[f32; 4]>,
}

const NO_ANCHOR: u32 = u32::MAX;

const IDENTITY: [f32; 4] = [1.0, 0.0, 0.0, 1.0];

/// The features' anchor patches in fixed-size slots of one buffer, so that the steady state
/// allocates nothing: freed slots are reused.
#[derive(Debug, Default)]
struct AnchorStore {
    data: Vec<f32>,
    free: Vec<u32>,
}

impl AnchorStore {
    fn alloc(&mut self) -> u32 {
        self.free.pop().unwrap_or_else(|| {
            let slot = (self.data.len() / affine::ANCHOR_LEN) as u32;
            self.data.resize(self.data.len() + affine::ANCHOR_LEN, 0.0);
            slot
        })
    }

    fn release(&mut self, slot: u32) {
        if slot != NO_ANCHOR {
            self.free.push(slot);
        }
    }

    fn get(&self, slot: u32) -> &[f32] {
        let i = slot as usize * affine::ANCHOR_LEN;
        &self.data[i..i + affine::ANCHOR_LEN]
    }

    /// Samples a new anchor of `l` at `p` into `slot` (allocated when [`NO_ANCHOR`]); returns
    /// the slot, or [`NO_ANCHOR`] (slot released) when the patch cannot be used.
    fn renew(&mut self, slot: u32, l: &Level, p: (f32, f32)) -> u32 {
        let slot = if slot == NO_ANCHOR {
            self.alloc()
        } else {
            slot
        };
        let i = slot as usize * affine::ANCHOR_LEN;
        if affine::sample_anchor(l, p, &mut self.data[i..i + affine::ANCHOR_LEN]) {
            slot
        } else {
            self.release(slot);
            NO_ANCHOR
        }
    }
}

impl FeatureSet {
    fn clear(&mut self) {
        self.ids.clear();
        self.pts.clear();
        self.norm.clear();
        self.lens.clear();
        self.vel.clear();
        self.slots.clear();
        self.warps.clear();
    }

    #[allow(clippy::too_many_arguments)]
    fn push(
        &mut self,
        id: u64,
        p: (f32, f32),
        n: (f64, f64),
        len: u32,
        v: (f64, f64),
        slot: u32,
        warp: [f32; 4],
    ) {
        self.ids.push(id);
        self.pts.push(p);
        self.norm.push(n);
        self.lens.push(len);
        self.vel.push(v);
        self.slots.push(slot);
        self.warps.push(warp);
    }
}

fn undistort(cams: &[Camera], cam: usize, p: (f32, f32)) -> Option<(f64, f64)> {
    let m = cams[cam].undistort_normalized(&Vector2::new(p.0 as f64, p.1 as f64))?;
    Some((m.x, m.y))
}

fn skew(t: &nalgebra::Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -t.z, t.y, t.z, 0.0, -t.x, -t.y, t.x, 0.0)
}

impl Tracker {
    /// A tracker for cam0 (and cam1 for stereo).
    pub fn new(
        params: TrackerParams,
        cam0: &CameraCalibration,
        cam1: Option<&CameraCalibration>,
    ) -> Self {
        let mut cams = vec![Camera::from_calibration(cam0)];
        let essential_01 = cam1.map(|c1| {
            cams.push(Camera::from_calibration(c1));
            let t_c1_c0 = c1.t_b_s.inverse() * cam0.t_b_s;
            skew(&t_c1_c0.translation.vector) * t_c1_c0.rotation.to_rotation_matrix().matrix()
        });
        Tracker {
            params,
            cams,
            essential_01,
            prev: Pyramid::default(),
            cur: Pyramid::default(),
            right: Pyramid::default(),
            detector: Detector::default(),
            feats: FeatureSet::default(),
            next: FeatureSet::default(),
            next_id: 0,
            prev_t: None,
            frame_index: 0,
            tracked: Vec::new(),
            keep: Vec::new(),
            kept_prev: Vec::new(),
            kept_cur: Vec::new(),
            new_pts: Vec::new(),
            inliers: Vec::new(),
            right_pts: Vec::new(),
            right_new: Vec::new(),
            right_checked: Vec::new(),
            right_tracked: Vec::new(),
            next_src: Vec::new(),
            gpu: None,
            anchors: AnchorStore::default(),
            aligned: Vec::new(),
            shift: Vec::new(),
            carried: Vec::new(),
        }
    }

    /// The same tracker on the GPU: pyramids, corner response and NMS, temporal tracking and the
    /// tracked features' stereo matches in one submit per frame; RANSAC, corner selection, the new
    /// corners' stereo matches and the bookkeeping stay on the CPU.
    pub fn with_gpu(mut self, ctx: GpuContext) -> Self {
        let front = GpuFrontend::new(&ctx);
        self.gpu = Some(Box::new(GpuTracking {
            ctx,
            front,
            out: GpuFrameOutput::default(),
            warned_overflow: false,
        }));
        self
    }

    /// Where the last frame's GPU time went (None on the CPU backend).
    pub fn last_gpu_timing(&self) -> Option<GpuTiming> {
        self.gpu.as_ref().map(|g| g.out.timing)
    }

    /// Whether tracking runs on the GPU.
    pub fn uses_gpu(&self) -> bool {
        self.gpu.is_some()
    }

    /// Refines every tracked feature by aligning its anchor patch with the current frame (in
    /// parallel); a feature whose alignment fails or moves farther than `anchor_max_px` keeps
    /// its frame-to-frame position and takes a new anchor there (the template update).
    ///
    /// `self.tracked` holds the forward tracks, not yet back-checked: an anchor alignment that
    /// succeeds (correlation with the feature's first appearance, within `anchor_max_px` of the
    /// track) is a stronger test than the forward-backward check, so only the others are
    /// back-tracked (the CPU tracks them now; the GPU backend already did).
    fn correct_drift(&mut self) {
        let (store, l0) = (&self.anchors, &self.cur.levels[0]);
        let max_d2 = self.params.anchor_max_px.powi(2);
        let fb_d2 = self.params.fb_threshold_px.powi(2);
        let ap = affine::AffineParams::default();
        let (prev, cur, klt_params) = (&self.prev, &self.cur, &self.params.klt);
        let gpu_back = self.gpu.as_deref().map(|g| &g.out.temporal);
        self.aligned.clear();
        self.aligned.resize(self.tracked.len(), None);
        self.tracked
            .par_iter_mut()
            .zip(self.feats.pts.par_iter())
            .zip(self.feats.slots.par_iter().zip(self.feats.warps.par_iter()))
            .zip(self.aligned.par_iter_mut())
            .enumerate()
            .for_each(|(i, (((q, &p), (&slot, &warp)), out))| {
                let Some(fwd) = *q else { return };
                if slot != NO_ANCHOR {
                    *out = affine::align(store.get(slot), l0, fwd, warp, &ap).filter(|r| {
                        (r.centre.0 - fwd.0).powi(2) + (r.centre.1 - fwd.1).powi(2) <= max_d2
                    });
                }
                if out.is_some() {
                    return;
                }
                let b = match gpu_back {
                    Some(t) => t[i].back,
                    None => klt::track(cur, prev, fwd, p, klt_params),
                };
                let ok = b.is_some_and(|b| (b.0 - p.0).powi(2) + (b.1 - p.1).powi(2) <= fb_d2);
                if !ok {
                    *q = None;
                }
            });
        for i in 0..self.tracked.len() {
            let Some(q) = self.tracked[i] else { continue };
            match self.aligned[i] {
                Some(r) => {
                    self.shift[i] = (r.centre.0 - q.0, r.centre.1 - q.1);
                    self.tracked[i] = Some(r.centre);
                    self.feats.warps[i] = r.warp;
                }
                None => {
                    self.feats.slots[i] =
                        self.anchors
                            .renew(self.feats.slots[i], &self.cur.levels[0], q);
                    self.feats.warps[i] = IDENTITY;
                }
            }
        }
    }

    fn focal(&self) -> f64 {
        let k = self.cams[0].k;
        0.5 * (k.fx + k.fy)
    }

    /// Processes one frame: `left` (and `right` for stereo) are 8-bit images of the calibrated
    /// size, row-major without padding. A frame of the wrong size or out of time order is refused
    /// and leaves the tracker as it was.
    pub fn process(
        &mut self,
        t_ns: TimestampNs,
        left: &[u8],
        right: Option<&[u8]>,
        out: &mut FrameFeatures,
    ) -> Result<(), FrontendError> {
        let (w, h) = (self.cams[0].width as usize, self.cams[0].height as usize);
        if left.len() != w * h {
            return Err(FrontendError::ImageSize {
                cam: 0,
                got: left.len(),
                want: w * h,
            });
        }
        if let (Some(r), Some(c1)) = (right, self.cams.get(1))
            && r.len() != (c1.width * c1.height) as usize
        {
            return Err(FrontendError::ImageSize {
                cam: 1,
                got: r.len(),
                want: (c1.width * c1.height) as usize,
            });
        }
        if let Some(p) = self.prev_t
            && t_ns <= p
        {
            return Err(FrontendError::TimeOrder { t_ns, prev_ns: p });
        }
        let levels = self.params.klt.levels + 1;
        std::mem::swap(&mut self.prev, &mut self.cur);
        let stereo = self.params.stereo && right.is_some() && self.cams.len() > 1;
        let (w1, h1) = self
            .cams
            .get(1)
            .map_or((w, h), |c| (c.width as usize, c.height as usize));
        let params = self.params;
        let max_d2 = params.fb_threshold_px * params.fb_threshold_px;
        if let Some(g) = self.gpu.as_deref_mut() {
            // 1. (GPU) Pyramids, corners, temporal tracking and its stereo matches.
            let input = GpuFrameInput {
                left,
                left_size: (w, h),
                right: right.filter(|_| stereo).map(|r| (r, (w1, h1))),
                track: &self.feats.pts,
                levels,
                detect_border: Some(params.detect.border),
                read_pyramids: stereo || params.anchor_max_px > 0.0,
                klt: &params.klt,
                fb_threshold_px: params.fb_threshold_px,
            };
            g.front
                .frame(&g.ctx, &input, &mut g.out, &mut self.cur, &mut self.right)?;
            if g.out.maxima_found > g.out.local_maxima.len() && !g.warned_overflow {
                tracing::warn!(
                    "GPU corner list overflowed ({} local maxima, {} kept); detection is no longer deterministic",
                    g.out.maxima_found,
                    g.out.local_maxima.len()
                );
                g.warned_overflow = true;
            }
            self.tracked.clear();
            if params.anchor_max_px > 0.0 {
                // Back-checked in `correct_drift` where the anchor does not confirm the track.
                self.tracked.extend(g.out.temporal.iter().map(|r| r.fwd));
            } else {
                self.tracked.extend(
                    self.feats
                        .pts
                        .iter()
                        .zip(&g.out.temporal)
                        .map(|(&p, r)| back_checked(p, r, max_d2)),
                );
            }
        } else {
            let (cur, rp) = (&mut self.cur, &mut self.right);
            rayon::join(
                || cur.build(left, w, h, levels),
                || {
                    if let (true, Some(r)) = (stereo, right) {
                        rp.build(r, w1, h1, levels);
                    }
                },
            );
            // 1. Temporal tracking with forward-backward check (with drift correction, the
            // back-check is left to `correct_drift`).
            if params.anchor_max_px > 0.0 {
                let (prev, cur) = (&self.prev, &self.cur);
                self.tracked.clear();
                self.tracked.resize(self.feats.pts.len(), None);
                self.feats
                    .pts
                    .par_iter()
                    .zip(self.tracked.par_iter_mut())
                    .for_each(|(&p, out)| *out = klt::track(prev, cur, p, p, &params.klt));
            } else {
                track_with_back_check(
                    &self.prev,
                    &self.cur,
                    &self.feats.pts,
                    &params,
                    &mut self.tracked,
                );
            }
        }
        let previous = self.feats.pts.len();
        let focal0 = self.focal();
        self.shift.clear();
        self.shift.resize(previous, (0.0, 0.0));
        if params.anchor_max_px > 0.0 {
            self.correct_drift();
        }
        let dt = self.prev_t.map_or(0.0, |p| (t_ns - p) as f64 * 1e-9);
        let frame_index = self.frame_index;
        let maxima = self.gpu.as_deref().map(|g| g.out.local_maxima.as_slice());

        // Steps 2 and 3 read the tracked points and cur's level 0 and write only their own
        // buffers, so on the CPU they run beside the tracked features' stereo matching (which
        // depends on neither); the results are those of running them one after the other.
        let mut ransac_and_detect = || {
            // 2. RANSAC on the survivors (previous and current undistorted coordinates).
            self.keep.clear();
            self.kept_prev.clear();
            self.kept_cur.clear();
            for (i, q) in self.tracked.iter().enumerate() {
                if let Some(q) = q
                    && let Some(n) = undistort(&self.cams, 0, *q)
                {
                    self.keep.push(i);
                    self.kept_prev.push(self.feats.norm[i]);
                    self.kept_cur.push(n);
                }
            }
            if params.ransac_threshold_px > 0.0 {
                fundamental_inliers(
                    &self.kept_prev,
                    &self.kept_cur,
                    params.ransac_threshold_px,
                    focal0,
                    params.ransac_iterations,
                    frame_index,
                    &mut self.inliers,
                );
            } else {
                self.inliers.clear();
                self.inliers.resize(self.keep.len(), true);
            }
            let next = &mut self.next;
            next.clear();
            self.next_src.clear();
            for (k, &i) in self.keep.iter().enumerate() {
                if !self.inliers[k] {
                    continue;
                }
                let q = self.tracked[i].expect("kept points were tracked");
                let (n, n0) = (self.kept_cur[k], self.kept_prev[k]);
                let v = if dt > 0.0 {
                    ((n.0 - n0.0) / dt, (n.1 - n0.1) / dt)
                } else {
                    (0.0, 0.0)
                };
                next.push(
                    self.feats.ids[i],
                    q,
                    n,
                    self.feats.lens[i] + 1,
                    v,
                    self.feats.slots[i],
                    self.feats.warps[i],
                );
                self.next_src.push(i);
            }
            let tracked = next.ids.len();
            // Anchors of the features that were lost go back to the store.
            self.carried.clear();
            self.carried.resize(self.feats.ids.len(), false);
            for &i in &self.next_src {
                self.carried[i] = true;
            }
            for (i, &c) in self.carried.iter().enumerate() {
                if !c {
                    self.anchors.release(self.feats.slots[i]);
                }
            }

            // 3. New corners where there is room.
            if next.pts.len() < params.max_features {
                self.new_pts.clear();
                let wanted = params.max_features - next.pts.len();
                match maxima {
                    Some(m) => self.detector.select_from(
                        (w, h),
                        m,
                        &next.pts,
                        wanted,
                        &params.detect,
                        &mut self.new_pts,
                    ),
                    None => self.detector.detect(
                        &self.cur.levels[0],
                        &next.pts,
                        wanted,
                        &params.detect,
                        &mut self.new_pts,
                    ),
                }
                for &p in &self.new_pts {
                    if let Some(n) = undistort(&self.cams, 0, p) {
                        let slot = if params.anchor_max_px > 0.0 {
                            self.anchors.renew(NO_ANCHOR, &self.cur.levels[0], p)
                        } else {
                            NO_ANCHOR
                        };
                        next.push(self.next_id, p, n, 1, (0.0, 0.0), slot, IDENTITY);
                        self.next_id += 1;
                    }
                }
            }
            tracked
        };
        let cpu_stereo = stereo && maxima.is_none();
        let tracked = if cpu_stereo {
            let (cur, right, pts, out) = (
                &self.cur,
                &self.right,
                &self.tracked,
                &mut self.right_tracked,
            );
            rayon::join(ransac_and_detect, || {
                track_some_with_back_check(cur, right, pts, &params, out)
            })
            .0
        } else {
            ransac_and_detect()
        };
        let next = &self.next;
        out.t_ns = t_ns;
        out.obs.clear();
        for i in 0..next.ids.len() {
            out.obs.push(FeatureObs {
                id: next.ids[i],
                cam: 0,
                u: next.pts[i].0,
                v: next.pts[i].1,
                x: next.norm[i].0,
                y: next.norm[i].1,
                vx: next.vel[i].0,
                vy: next.vel[i].1,
                track_len: next.lens[i],
            });
        }

        // 4. Stereo: cam0 -> cam1 with back-check and epipolar gating. Tracked features were
        // matched above (CPU) or in the frame's submit (GPU); new corners are matched here.
        if stereo {
            self.right_pts.clear();
            match self.gpu.as_deref() {
                Some(g) => {
                    self.right_pts
                        .extend(self.next_src.iter().zip(&next.pts).map(|(&i, &p)| {
                            // The GPU matched the frame-to-frame position; the drift
                            // correction's shift carries over to cam1 (the stereo map
                            // is locally a translation at this scale).
                            let d = self.shift[i];
                            back_checked((p.0 - d.0, p.1 - d.1), &g.out.stereo[i], max_d2)
                                .map(|q| (q.0 + d.0, q.1 + d.1))
                        }))
                }
                None => self
                    .right_pts
                    .extend(self.next_src.iter().map(|&i| self.right_tracked[i])),
            }
            track_with_back_check(
                &self.cur,
                &self.right,
                &next.pts[tracked..],
                &params,
                &mut self.right_new,
            );
            self.right_pts.extend_from_slice(&self.right_new);
            let e = self.essential_01.expect("stereo has an epipolar matrix");
            let thr = (params.epipolar_threshold_px / focal0).powi(2);
            let (cams, cur, right) = (&self.cams, &self.cur, &self.right);
            self.right_checked.clear();
            self.right_checked.resize(next.pts.len(), None);
            self.right_checked
                .par_iter_mut()
                .enumerate()
                .for_each(|(i, slot)| {
                    let Some(q) = self.right_pts[i] else { return };
                    let Some(n1) = undistort(cams, 1, q) else {
                        return;
                    };
                    if sampson_sq(&e, next.norm[i], n1) > thr {
                        return;
                    }
                    if params.reject_ambiguous_stereo {
                        let (x0, y0) = next.norm[i];
                        // The epipolar line in cam1, a x + b y + c = 0 (normalised), runs
                        // along (b, -a); in pixels along (b fx, -a fy).
                        let l = e * nalgebra::Vector3::new(x0, y0, 1.0);
                        let k1 = cams[1].k;
                        let d = Vector2::new(l.y * k1.fx, -l.x * k1.fy);
                        let d = if d.norm() > 0.0 {
                            d.normalize()
                        } else {
                            Vector2::x()
                        };
                        if stereo_check::is_ambiguous(
                            &cur.levels[0],
                            &right.levels[0],
                            next.pts[i],
                            q,
                            (d.x as f32, d.y as f32),
                        ) {
                            return;
                        }
                    }
                    *slot = Some((q, n1));
                });
            for i in 0..next.pts.len() {
                let Some((q, n1)) = self.right_checked[i] else {
                    continue;
                };
                out.obs.push(FeatureObs {
                    id: next.ids[i],
                    cam: 1,
                    u: q.0,
                    v: q.1,
                    x: n1.0,
                    y: n1.1,
                    vx: 0.0,
                    vy: 0.0,
                    track_len: next.lens[i],
                });
            }
        }
        out.tracked = tracked;
        out.previous = previous;
        std::mem::swap(&mut self.feats, &mut self.next);
        self.prev_t = Some(t_ns);
        self.frame_index += 1;
        Ok(())
    }
}
