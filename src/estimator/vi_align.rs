//! Monocular visual-inertial alignment (VINS-Mono, Qin et al. T-RO 2018, section V): how a
//! single camera that starts in motion gets its scale, gravity and velocity.
//!
//! A monocular start in motion knows neither its speed nor the scale of what it sees, and the
//! mean specific force is gravity plus an unknown acceleration: the "moving" initialisation of
//! the window (tilt from the mean accelerometer, velocity 0 with a 1 m/s prior) then starts
//! with a wrong tilt and a scale the optimiser must find from a poor guess. Alignment instead
//! solves for them from a short batch of frames:
//!
//! 1. structure from motion up to scale ([`crate::geometry::two_view`]): the relative pose of
//!    the earliest frame with enough parallax to the newest (essential matrix in RANSAC), the
//!    points they share, each other frame's pose against those points (Gauss-Newton from its
//!    neighbour's pose), then every point seen twice, and two rounds of re-posing and
//!    re-triangulation in place of a bundle adjustment;
//! 2. the gyro bias, from the visual rotations between consecutive frames against the
//!    preintegrated ones (first order, through the preintegration's bias Jacobian), after which
//!    the preintegrations are re-integrated at it;
//! 3. one linear least-squares solve for every frame's velocity, gravity and the metric scale,
//!    from the preintegrated velocity and position increments (in the frame of the SfM
//!    reference camera, `c0`); its covariance under assumed noise gives the scale's relative
//!    standard deviation, which refuses near-degenerate motion (constant velocity leaves the
//!    scale unobservable);
//! 4. gravity refined to its known norm on its tangent sphere (two unknowns instead of three),
//!    re-solving velocities and scale, four times; unlike VINS-Mono this solve also estimates
//!    the accelerometer bias (with a zero-mean prior), because a fixed gravity norm leaves the
//!    bias along gravity nowhere to go but the scale (on the simulator's gentle vicon-easy
//!    flight a small bias put the scale far off: `BENCHMARKS.md`). The scale's spread is taken
//!    from this solve.
//!
//! Every refusal is an [`AlignError`] that says why, and the caller retries with more frames.

use std::collections::HashMap;

use nalgebra::{DMatrix, DVector, Isometry3, Rotation3, UnitQuaternion, Vector2, Vector3};

use crate::geometry::so3;
use crate::geometry::two_view::{essential_ransac, recover_pose, refine_pose, triangulate};
use crate::imu::{ImuBias, ImuError, NavState, Preintegration, PreintegrationParams};
use crate::types::{ImuSample, TimestampNs};

/// One frame's cam0 observations: feature id and undistorted normalised coordinates.
#[derive(Debug, Clone, Default)]
pub struct AlignFrame {
    pub t_ns: TimestampNs,
    pub features: Vec<(u64, Vector2<f64>)>,
}

/// Thresholds of the alignment.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignParams {
    /// cam0 focal length, px (converts the pixel thresholds to normalised units).
    pub focal_px: f64,
    /// Fewest frames to try with.
    pub min_frames: usize,
    /// Mean feature displacement between the SfM reference pair, px (VINS-Mono: 30 at f = 460).
    pub min_parallax_px: f64,
    /// Fewest features common to the reference pair.
    pub min_common: usize,
    /// Sampson threshold of the essential-matrix RANSAC, px.
    pub ransac_px: f64,
    /// Largest reprojection error of a triangulated point in any view, px.
    pub max_reprojection_px: f64,
    /// Smallest ray angle of a triangulation, degrees.
    pub min_ray_deg: f64,
    /// Fewest triangulated points the SfM must end with, and the fewest a frame is posed on.
    pub min_points: usize,
    /// Largest `| |g| - G |` of the unconstrained gravity estimate, m/s^2 (VINS-Mono: 1.0): a
    /// larger error says the SfM or the timing is wrong, not that gravity is.
    pub max_gravity_error: f64,
    /// Largest relative standard deviation of the scale under the assumed noise.
    pub max_scale_rel_std: f64,
    /// Prior standard deviation of each accelerometer-bias axis in the refined solve, m/s^2.
    /// The bias along gravity is what a fixed gravity norm cannot absorb, and over a second or
    /// two of gentle flight it trades with the scale (`BENCHMARKS.md`, monocular start in
    /// motion); estimating it makes the scale's spread honest, and the prior keeps the
    /// components across gravity (which trade with the tilt until the vehicle turns) bounded.
    pub accel_bias_prior: f64,
    /// Largest speed and gyro-bias norm accepted (the estimator's failure limits).
    pub max_speed: f64,
    pub max_gyro_bias: f64,
}

impl Default for AlignParams {
    fn default() -> Self {
        AlignParams {
            focal_px: 460.0,
            min_frames: 6,
            min_parallax_px: 20.0,
            min_common: 30,
            ransac_px: 1.5,
            max_reprojection_px: 3.0,
            min_ray_deg: 1.0,
            min_points: 25,
            max_gravity_error: 1.0,
            accel_bias_prior: 0.2,
            max_scale_rel_std: 0.3,
            max_speed: 20.0,
            max_gyro_bias: 1.0,
        }
    }
}

/// Why the frames do not (yet) give an alignment. All but `Imu` mean "try again later".
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AlignError {
    #[error("{0} frames: too few to align")]
    TooFewFrames(usize),
    #[error(
        "too little parallax: best pair has {common} common features and {parallax_px:.1} px mean parallax"
    )]
    Parallax { common: usize, parallax_px: f64 },
    #[error("frame {0} could not be posed against the triangulated points")]
    Pose(usize),
    #[error("only {0} points triangulated")]
    TooFewPoints(usize),
    #[error("the {0} system is singular (the motion does not excite it)")]
    Singular(&'static str),
    #[error("gyro bias {0:.3} rad/s is beyond the limit")]
    GyroBias(f64),
    #[error("scale {scale:.4} (relative std {rel_std:.3}) is not positive or too uncertain")]
    Scale { scale: f64, rel_std: f64 },
    #[error("gravity norm {0:.3} m/s^2 is too far from its known value")]
    GravityNorm(f64),
    #[error("speed {0:.2} m/s is beyond the limit")]
    Speed(f64),
    #[error("non-finite result")]
    NonFinite,
    #[error("preintegration failed: {0}")]
    Imu(#[from] ImuError),
}

/// A successful alignment: states in a gravity-aligned world (z up, origin and heading of the
/// first frame's body, as the static initialisation sets them).
#[derive(Debug, Clone)]
pub struct Alignment {
    /// `R_w_b`, position and velocity of every input frame, in order.
    pub states: Vec<NavState>,
    pub gyro_bias: Vector3<f64>,
    /// From the refined solve (a prior of `accel_bias_prior` towards zero), m/s^2.
    pub accel_bias: Vector3<f64>,
    /// Metres per SfM unit.
    pub scale: f64,
    pub scale_rel_std: f64,
    /// `|g| - G` of the unconstrained solve, m/s^2.
    pub gravity_error: f64,
    /// Triangulated points, world frame, m.
    pub points: Vec<(u64, Vector3<f64>)>,
    /// Index of the SfM reference frame and its parallax to the newest, px.
    pub reference: usize,
    pub parallax_px: f64,
}

/// Up-to-scale reconstruction: `T_c_c0` of every frame and the points in `c0`.
#[derive(Debug, Clone)]
pub struct Sfm {
    pub poses: Vec<Isometry3<f64>>,
    pub points: HashMap<u64, Vector3<f64>>,
    pub reference: usize,
    pub parallax_px: f64,
}

/// Aligns `frames` (time order) with the IMU. `t_b_c` is cam0's extrinsic, `imu` must cover
/// the frames' span.
pub fn align(
    frames: &[AlignFrame],
    imu: &[ImuSample],
    t_b_c: &Isometry3<f64>,
    imu_params: &PreintegrationParams,
    p: &AlignParams,
) -> Result<Alignment, AlignError> {
    if frames.len() < p.min_frames.max(3) {
        return Err(AlignError::TooFewFrames(frames.len()));
    }
    let sfm = structure_from_motion(frames, p)?;
    let mut preints = frames
        .windows(2)
        .map(|w| Preintegration::new(imu, w[0].t_ns, w[1].t_ns, ImuBias::default(), *imu_params))
        .collect::<Result<Vec<_>, _>>()?;
    // Body attitude and camera centre in c0: R_c0_b = R_c0_c R_c_b.
    let r_c_b = t_b_c.rotation.inverse();
    let rot: Vec<UnitQuaternion<f64>> = sfm
        .poses
        .iter()
        .map(|t| t.rotation.inverse() * r_c_b)
        .collect();
    let centres: Vec<Vector3<f64>> = sfm
        .poses
        .iter()
        .map(|t| t.inverse().translation.vector)
        .collect();
    let bg = gyro_bias(&rot, &preints)?;
    if bg.norm() > p.max_gyro_bias {
        return Err(AlignError::GyroBias(bg.norm()));
    }
    let bias = ImuBias::new(bg, Vector3::zeros());
    for pre in &mut preints {
        pre.repropagate(&bias)?;
    }
    let g_norm = imu_params.gravity.norm();
    let p_bc = t_b_c.translation.vector;
    let lin = linear_alignment(&rot, &centres, &preints, &p_bc, None, None)?;
    let gravity_error = lin.gravity.norm() - g_norm;
    // Only the sign is checked here: with the norm of gravity free, a gentle acceleration
    // trades with it and the scale's spread says little about the refined solution's.
    if lin.scale.is_nan() || lin.scale <= 0.0 {
        return Err(AlignError::Scale {
            scale: lin.scale,
            rel_std: lin.scale_rel_std,
        });
    }
    if gravity_error.abs() > p.max_gravity_error {
        return Err(AlignError::GravityNorm(lin.gravity.norm()));
    }
    let mut g = lin.gravity.normalize() * g_norm;
    let mut sol = lin;
    for _ in 0..4 {
        sol = linear_alignment(
            &rot,
            &centres,
            &preints,
            &p_bc,
            Some(g),
            Some(p.accel_bias_prior),
        )?;
        g = sol.gravity.normalize() * g_norm;
    }
    if sol.scale.is_nan() || sol.scale <= 0.0 || sol.scale_rel_std > p.max_scale_rel_std {
        return Err(AlignError::Scale {
            scale: sol.scale,
            rel_std: sol.scale_rel_std,
        });
    }
    // World: gravity along -z, heading and origin of the first body frame.
    let r_w_c0 = UnitQuaternion::rotation_between(&g, &-Vector3::z()).unwrap_or_else(|| {
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
    });
    let yaw = Rotation3::from(r_w_c0 * rot[0]).euler_angles().2;
    let r_w_c0 = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), -yaw) * r_w_c0;
    let s = sol.scale;
    let body = |k: usize| s * centres[k] - rot[k] * p_bc;
    let origin = body(0);
    let states: Vec<NavState> = (0..frames.len())
        .map(|k| NavState {
            rotation: r_w_c0 * rot[k],
            position: r_w_c0 * (body(k) - origin),
            velocity: r_w_c0 * sol.velocities[k],
        })
        .collect();
    let finite = states.iter().all(|x| {
        x.position
            .iter()
            .chain(x.velocity.iter())
            .chain(x.rotation.coords.iter())
            .all(|v| v.is_finite())
    });
    if !finite {
        return Err(AlignError::NonFinite);
    }
    let speed = states.iter().map(|x| x.velocity.norm()).fold(0.0, f64::max);
    if speed > p.max_speed {
        return Err(AlignError::Speed(speed));
    }
    let mut points: Vec<(u64, Vector3<f64>)> = sfm
        .points
        .iter()
        .map(|(&id, x)| (id, r_w_c0 * (s * x - origin)))
        .collect();
    points.sort_by_key(|(id, _)| *id);
    Ok(Alignment {
        states,
        gyro_bias: bg,
        accel_bias: sol.accel_bias,
        scale: s,
        scale_rel_std: sol.scale_rel_std,
        gravity_error,
        points,
        reference: sfm.reference,
        parallax_px: sfm.parallax_px,
    })
}

/// Step 1: poses `T_c_c0` and points up to scale (the reference frame's camera is `c0`).
pub fn structure_from_motion(frames: &[AlignFrame], p: &AlignParams) -> Result<Sfm, AlignError> {
    let n = frames.len();
    if n < 2 {
        return Err(AlignError::TooFewFrames(n));
    }
    let maps: Vec<HashMap<u64, Vector2<f64>>> = frames
        .iter()
        .map(|f| f.features.iter().copied().collect())
        .collect();
    let f = p.focal_px;
    let last = n - 1;
    // The earliest frame with enough parallax to the newest and a relative pose.
    let mut best = (0usize, 0.0f64);
    let mut found = None;
    for (l, frame) in frames.iter().enumerate().take(last) {
        let common: Vec<(u64, Vector2<f64>, Vector2<f64>)> = frame
            .features
            .iter()
            .filter_map(|(id, a)| maps[last].get(id).map(|b| (*id, *a, *b)))
            .collect();
        let parallax = common.iter().map(|(_, a, b)| (a - b).norm()).sum::<f64>() * f
            / common.len().max(1) as f64;
        if common.len() > best.0 || (common.len() >= p.min_common && parallax > best.1) {
            best = (common.len(), parallax);
        }
        if common.len() < p.min_common || parallax < p.min_parallax_px {
            continue;
        }
        let p1: Vec<_> = common.iter().map(|c| c.1).collect();
        let p2: Vec<_> = common.iter().map(|c| c.2).collect();
        let Some((e, mask)) = essential_ransac(&p1, &p2, p.ransac_px / f, 200, 0x5f3 + l as u64)
        else {
            continue;
        };
        let inliers = mask.iter().filter(|m| **m).count();
        let Some((pose, front)) = recover_pose(&e, &p1, &p2, &mask) else {
            continue;
        };
        if inliers < p.min_common || front * 10 < inliers * 9 {
            continue;
        }
        found = Some((l, pose, parallax));
        break;
    }
    let Some((l, t_last_l, parallax_px)) = found else {
        return Err(AlignError::Parallax {
            common: best.0,
            parallax_px: best.1,
        });
    };
    let mut poses: Vec<Option<Isometry3<f64>>> = vec![None; n];
    poses[l] = Some(Isometry3::identity());
    poses[last] = Some(t_last_l);
    let mut points: HashMap<u64, Vector3<f64>> = HashMap::new();
    let tri = Triangulator { p, maps: &maps };
    tri.pair(&poses, l, last, &mut points);
    // Forward from the reference, then backward, each frame posed from its neighbour.
    let order: Vec<(usize, usize)> = (l + 1..last)
        .map(|k| (k, k - 1))
        .chain((0..l).rev().map(|k| (k, k + 1)))
        .collect();
    for (k, from) in order {
        let init = poses[from].expect("posed neighbour");
        let pose = tri.pose(k, &init, &points).ok_or(AlignError::Pose(k))?;
        poses[k] = Some(pose);
        tri.pair(&poses, k, if k > l { last } else { l }, &mut points);
    }
    let mut poses: Vec<Isometry3<f64>> = poses.into_iter().map(|t| t.expect("posed")).collect();
    points = tri.all(&poses);
    for _ in 0..2 {
        for k in (0..n).filter(|&k| k != l) {
            poses[k] = tri.pose(k, &poses[k], &points).ok_or(AlignError::Pose(k))?;
        }
        points = tri.all(&poses);
    }
    if points.len() < p.min_points {
        return Err(AlignError::TooFewPoints(points.len()));
    }
    Ok(Sfm {
        poses,
        points,
        reference: l,
        parallax_px,
    })
}

/// A camera pose `T_c_c0` and a feature's observation in it.
type View = (Isometry3<f64>, Vector2<f64>);

struct Triangulator<'a> {
    p: &'a AlignParams,
    maps: &'a [HashMap<u64, Vector2<f64>>],
}

impl Triangulator<'_> {
    /// The point seen from `views` (`T_c_c0`, observation), if it is in front of every view,
    /// reprojects within the threshold and its extreme rays are far enough apart.
    fn checked(&self, views: &[View]) -> Option<Vector3<f64>> {
        let (poses, obs): (Vec<_>, Vec<_>) = views.iter().copied().unzip();
        let x = triangulate(&poses, &obs)?;
        let max_err = self.p.max_reprojection_px / self.p.focal_px;
        let mut rays = Vec::with_capacity(views.len());
        for (t, o) in views {
            let pc = t.rotation * x + t.translation.vector;
            if pc.z <= 0.0 || (pc.xy() / pc.z - o).norm() > max_err {
                return None;
            }
            rays.push(t.rotation.inverse() * o.push(1.0).normalize());
        }
        let min_cos = self.p.min_ray_deg.to_radians().cos();
        let wide = rays
            .iter()
            .enumerate()
            .any(|(i, a)| rays[i + 1..].iter().any(|b| a.dot(b) < min_cos));
        wide.then_some(x)
    }

    /// Triangulates the features of frames `a` and `b` not yet in `points`.
    fn pair(
        &self,
        poses: &[Option<Isometry3<f64>>],
        a: usize,
        b: usize,
        points: &mut HashMap<u64, Vector3<f64>>,
    ) {
        let (Some(ta), Some(tb)) = (poses[a], poses[b]) else {
            return;
        };
        for (id, xa) in &self.maps[a] {
            if points.contains_key(id) {
                continue;
            }
            if let Some(xb) = self.maps[b].get(id)
                && let Some(x) = self.checked(&[(ta, *xa), (tb, *xb)])
            {
                points.insert(*id, x);
            }
        }
    }

    /// Every feature seen in two or more frames, from all its views.
    fn all(&self, poses: &[Isometry3<f64>]) -> HashMap<u64, Vector3<f64>> {
        let mut views: HashMap<u64, Vec<View>> = HashMap::new();
        for (t, m) in poses.iter().zip(self.maps) {
            for (id, x) in m {
                views.entry(*id).or_default().push((*t, *x));
            }
        }
        views
            .into_iter()
            .filter(|(_, v)| v.len() >= 2)
            .filter_map(|(id, v)| self.checked(&v).map(|x| (id, x)))
            .collect()
    }

    /// Frame `k`'s pose against the known points, from `init`.
    fn pose(
        &self,
        k: usize,
        init: &Isometry3<f64>,
        points: &HashMap<u64, Vector3<f64>>,
    ) -> Option<Isometry3<f64>> {
        let (pts, obs): (Vec<Vector3<f64>>, Vec<Vector2<f64>>) = self.maps[k]
            .iter()
            .filter_map(|(id, o)| points.get(id).map(|x| (*x, *o)))
            .unzip();
        if pts.len() < self.p.min_points.clamp(6, 15) {
            return None;
        }
        let huber = self.p.max_reprojection_px / self.p.focal_px;
        let (pose, rms) = refine_pose(init, &pts, &obs, huber, 10)?;
        (rms < 3.0 * huber).then_some(pose)
    }
}

/// Step 2: the gyro bias that best explains the visual relative rotations of consecutive body
/// frames (`rot[k]` = `R_c0_bk`), linearised through each preintegration's bias Jacobian about
/// its linearisation point (returned as an absolute bias).
pub fn gyro_bias(
    rot: &[UnitQuaternion<f64>],
    preints: &[Preintegration],
) -> Result<Vector3<f64>, AlignError> {
    if preints.is_empty() || rot.len() != preints.len() + 1 {
        return Err(AlignError::TooFewFrames(rot.len()));
    }
    let mut a = nalgebra::Matrix3::zeros();
    let mut b = Vector3::zeros();
    let lin = preints[0].bias_linearisation().gyro;
    for (k, pre) in preints.iter().enumerate() {
        let visual = rot[k].inverse() * rot[k + 1];
        let j = pre.bias_jacobians().rot_gyro;
        // dR Exp(J dbg) = visual  =>  J dbg = Log(dR^T visual); the deltas share `lin`.
        let shift = j * (pre.bias_linearisation().gyro - lin);
        let r = so3::log(&(pre.delta().rotation.inverse() * visual)) + shift;
        a += j.transpose() * j;
        b += j.transpose() * r;
    }
    let x = a
        .cholesky()
        .ok_or(AlignError::Singular("gyro bias"))?
        .solve(&b);
    let bg = lin + x;
    if bg.iter().all(|v| v.is_finite()) {
        Ok(bg)
    } else {
        Err(AlignError::NonFinite)
    }
}

/// Assumed noise of the alignment's equations: position (SfM centres and preintegrated
/// position, m) and velocity (preintegrated velocity, m/s, with what the linear bias model
/// leaves). They weight the two kinds of rows and give the scale's standard deviation.
const SIGMA_POSITION_M: f64 = 0.005;
const SIGMA_VELOCITY_MPS: f64 = 0.01;

/// The solution of one linear alignment.
#[derive(Debug, Clone)]
pub struct LinearAlignment {
    /// Velocity of each frame in `c0`, m/s.
    pub velocities: Vec<Vector3<f64>>,
    /// Gravity in `c0`, m/s^2 (its norm is free unless `gravity` was given).
    pub gravity: Vector3<f64>,
    pub scale: f64,
    pub scale_rel_std: f64,
    /// Zero unless solved for, m/s^2.
    pub accel_bias: Vector3<f64>,
}

/// Steps 3 and 4: velocities, gravity and scale from the relations of each consecutive pair
/// `(i, j)` (`T = t_j - t_i`, `R_k = R_c0_bk`, `p_k = s c_k - R_k p_bc` the body position from the
/// camera centre `c_k`):
///
/// ```text
/// s (c_j - c_i) - v_i T - g T^2/2 = R_i dp + (R_j - R_i) p_bc
/// v_j - v_i - g T                = R_i dv
/// ```
///
/// With `gravity = Some(g0)` (norm fixed), gravity is `g0 + B w` with `B` a basis of the plane
/// normal to `g0` and only `w` is solved (then the result's gravity is `g0 + B w`). With
/// `accel_bias_prior = Some(sigma)` the accelerometer bias `b_a` is solved too, through the
/// preintegration's Jacobians (`dp + J_pa b_a`, `dv + J_va b_a`, linearised at its bias), with
/// a zero-mean prior of `sigma` per axis.
pub fn linear_alignment(
    rot: &[UnitQuaternion<f64>],
    centres: &[Vector3<f64>],
    preints: &[Preintegration],
    p_bc: &Vector3<f64>,
    gravity: Option<Vector3<f64>>,
    accel_bias_prior: Option<f64>,
) -> Result<LinearAlignment, AlignError> {
    let n = rot.len();
    if n < 3 || centres.len() != n || preints.len() + 1 != n {
        return Err(AlignError::TooFewFrames(n));
    }
    let basis = gravity.map(|g0| {
        let up = g0.normalize();
        let helper = if up.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let b1 = (helper - up * up.dot(&helper)).normalize();
        let b2 = up.cross(&b1);
        (g0, nalgebra::Matrix3x2::from_columns(&[b1, b2]))
    });
    let ng = if basis.is_some() { 2 } else { 3 };
    let nb = if accel_bias_prior.is_some() { 3 } else { 0 };
    let cols = 3 * n + ng + 1 + nb;
    let (ig, is, ib) = (3 * n, 3 * n + ng, 3 * n + ng + 1);
    let rows = 6 * (n - 1) + nb;
    let mut a = DMatrix::<f64>::zeros(rows, cols);
    let mut y = DVector::<f64>::zeros(rows);
    if let Some(sigma) = accel_bias_prior {
        for k in 0..3 {
            a[(6 * (n - 1) + k, ib + k)] = 1.0 / sigma;
        }
    }
    for (i, pre) in preints.iter().enumerate() {
        let j = i + 1;
        let t = pre.dt_s();
        let d = pre.delta();
        let (ri, rj) = (rot[i], rot[j]);
        let r0 = 6 * i;
        let (wp, wv) = (1.0 / SIGMA_POSITION_M, 1.0 / SIGMA_VELOCITY_MPS);
        // Gravity coefficient of each block: -T^2/2 I (position) and -T I (velocity).
        let mut rhs_p = ri * d.position + (rj * p_bc - ri * p_bc);
        let mut rhs_v = ri * d.velocity;
        for k in 0..3 {
            a[(r0 + k, 3 * i + k)] = -t * wp;
            a[(r0 + 3 + k, 3 * i + k)] = -wv;
            a[(r0 + 3 + k, 3 * j + k)] = wv;
        }
        let dc = centres[j] - centres[i];
        for k in 0..3 {
            a[(r0 + k, is)] = dc[k] * wp;
        }
        match &basis {
            None => {
                for k in 0..3 {
                    a[(r0 + k, ig + k)] = -0.5 * t * t * wp;
                    a[(r0 + 3 + k, ig + k)] = -t * wv;
                }
            }
            Some((g0, b)) => {
                rhs_p += 0.5 * t * t * g0;
                rhs_v += t * g0;
                let (bp, bv) = (b * (-0.5 * t * t * wp), b * (-t * wv));
                a.view_mut((r0, ig), (3, 2)).copy_from(&bp);
                a.view_mut((r0 + 3, ig), (3, 2)).copy_from(&bv);
            }
        }
        if nb > 0 {
            let j = pre.bias_jacobians();
            let ri_m = ri.to_rotation_matrix().into_inner();
            a.view_mut((r0, ib), (3, 3))
                .copy_from(&(ri_m * j.pos_accel * -wp));
            a.view_mut((r0 + 3, ib), (3, 3))
                .copy_from(&(ri_m * j.vel_accel * -wv));
        }
        y.rows_mut(r0, 3).copy_from(&(rhs_p * wp));
        y.rows_mut(r0 + 3, 3).copy_from(&(rhs_v * wv));
    }
    let ata = a.transpose() * &a;
    let aty = a.transpose() * &y;
    let chol = ata
        .cholesky()
        .ok_or(AlignError::Singular("velocity-gravity-scale"))?;
    let x = chol.solve(&aty);
    let cov_ss = chol.inverse()[(is, is)];
    if !(x.iter().all(|v| v.is_finite()) && cov_ss.is_finite() && cov_ss > 0.0) {
        return Err(AlignError::Singular("velocity-gravity-scale"));
    }
    let scale = x[is];
    let gravity = match &basis {
        None => Vector3::new(x[ig], x[ig + 1], x[ig + 2]),
        Some((g0, b)) => g0 + b * Vector2::new(x[ig], x[ig + 1]),
    };
    Ok(LinearAlignment {
        velocities: (0..n)
            .map(|k| Vector3::new(x[3 * k], x[3 * k + 1], x[3 * k + 2]))
            .collect(),
        gravity,
        scale,
        scale_rel_std: cov_ss.sqrt() / scale.abs().max(1e-12),
        accel_bias: if nb > 0 {
            Vector3::new(x[ib], x[ib + 1], x[ib + 2])
        } else {
            Vector3::zeros()
        },
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::estimator::static_init::tilt_error_deg;
    use crate::sim::imu::ImuSynth;
    use crate::sim::motion::{Lissajous, Motion, Wave};
    use nalgebra::{Matrix3, Point3, Translation3};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// cam0 of EuRoC-like body axes (x up, y right, z forward): optical x = body y, y = -x.
    fn t_b_c() -> Isometry3<f64> {
        let r = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        Isometry3::from_parts(
            Translation3::new(-0.02, -0.06, 0.01),
            UnitQuaternion::from_matrix(&r),
        )
    }

    struct Case {
        frames: Vec<AlignFrame>,
        imu: Vec<ImuSample>,
        truth: Vec<NavState>,
    }

    /// A flight of `motion`, frames every 0.1 s from t = 1 s, points on a shell around it, a
    /// gyro bias, and `px` of pixel noise.
    fn case(motion: &dyn Motion, bg: Vector3<f64>, frames: usize, px: f64) -> Case {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let pts: Vec<Vector3<f64>> = (0..3000)
            .map(|_| {
                let d = Vector3::new(
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                    rng.random_range(-1.0..1.0),
                );
                d.normalize() * rng.random_range(4.0..9.0) + Vector3::new(0.0, 0.0, 1.0)
            })
            .collect();
        let imu = (0..=600)
            .map(|k| {
                let t = k as f64 * 0.005;
                let (w, a) = ImuSynth::ideal(&motion.state(t));
                ImuSample {
                    t_ns: k * 5_000_000,
                    gyro: w + bg,
                    accel: a,
                }
            })
            .collect();
        let mut out = Vec::new();
        let mut truth = Vec::new();
        for f in 0..frames {
            let t = 1.0 + 0.1 * f as f64;
            let s = motion.state(t);
            let t_c_w = (s.pose * t_b_c()).inverse();
            let mut features = Vec::new();
            for (id, x) in pts.iter().enumerate() {
                let pc = t_c_w * Point3::from(*x);
                if pc.z < 0.5 || (pc.x / pc.z).abs() > 0.7 || (pc.y / pc.z).abs() > 0.5 {
                    continue;
                }
                let noise = Vector2::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
                features.push((id as u64, pc.coords.xy() / pc.z + noise * (px / 460.0)));
            }
            out.push(AlignFrame {
                t_ns: (t * 1e9).round() as i64,
                features,
            });
            truth.push(NavState::from_pose(&s.pose, s.velocity));
        }
        Case {
            frames: out,
            imu,
            truth,
        }
    }

    fn flight() -> Lissajous {
        Lissajous {
            centre: Vector3::new(0.0, 0.0, 1.0),
            waves: vec![Wave {
                amp: Vector3::new(1.0, 0.8, 0.3),
                freq: Vector3::new(1.3, 1.7, 2.1),
                phase: Vector3::new(0.0, 0.5, 1.0),
            }],
            yaw_mean: 0.3,
            yaw_amp: 0.4,
            yaw_freq: 0.9,
            rest_s: -10.0,
            ramp_s: 1.0,
            duration_s: 5.0,
        }
    }

    fn align_case(c: &Case) -> Result<Alignment, AlignError> {
        align(
            &c.frames,
            &c.imu,
            &t_b_c(),
            &PreintegrationParams::default(),
            &AlignParams::default(),
        )
    }

    #[test]
    fn recovers_scale_gravity_velocity_and_gyro_bias() {
        let bg = Vector3::new(0.01, -0.02, 0.015);
        let c = case(&flight(), bg, 11, 0.5);
        let a = align_case(&c).unwrap();
        let (n, t) = (c.truth.len() - 1, &c.truth);
        // Scale: the distance flown, 0.1 s apart and end to end, within 2 %.
        let d_est = (a.states[n].position - a.states[0].position).norm();
        let d_true = (t[n].position - t[0].position).norm();
        assert!((d_est / d_true - 1.0).abs() < 0.02, "{d_est} vs {d_true}");
        assert!((a.gyro_bias - bg).norm() < 5e-3, "{:?}", a.gyro_bias);
        assert!(a.gravity_error.abs() < 0.3, "{}", a.gravity_error);
        for (e, g) in a.states.iter().zip(t) {
            // Gravity direction: the tilt of each body frame within 1 degree.
            assert!(tilt_error_deg(&e.rotation, &g.rotation) < 1.0);
            // Velocity in the body frame (heading-free), within 5 cm/s.
            let (ve, vg) = (
                e.rotation.inverse() * e.velocity,
                g.rotation.inverse() * g.velocity,
            );
            assert!((ve - vg).norm() < 0.05, "{ve} vs {vg}");
        }
        assert!(a.points.len() > 100);
        eprintln!(
            "scale std {:.4}, |g| error {:.3}, bias error {:.5}, ref {} at {:.1} px",
            a.scale_rel_std,
            a.gravity_error,
            (a.gyro_bias - bg).norm(),
            a.reference,
            a.parallax_px
        );
    }

    /// A straight line at constant velocity and attitude: the accelerometer sees gravity only
    /// and scale trades with speed.
    struct Cruise;
    impl Motion for Cruise {
        fn duration(&self) -> f64 {
            5.0
        }
        fn translational(&self, t: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
            let v = Vector3::new(0.6, 0.3, 0.0);
            (v * t, v, Vector3::zeros())
        }
        fn rotation(&self, _: f64) -> UnitQuaternion<f64> {
            crate::sim::motion::multirotor_attitude(&Vector3::zeros(), 0.0)
        }
    }

    /// Hovering in place, turning at this rate (rad/s).
    struct Turn(f64);
    impl Motion for Turn {
        fn duration(&self) -> f64 {
            5.0
        }
        fn translational(&self, _: f64) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
            (
                Vector3::new(0.0, 0.0, 1.0),
                Vector3::zeros(),
                Vector3::zeros(),
            )
        }
        fn rotation(&self, t: f64) -> UnitQuaternion<f64> {
            crate::sim::motion::multirotor_attitude(&Vector3::zeros(), self.0 * t)
        }
    }

    #[test]
    fn refuses_degenerate_motion() {
        let bg = Vector3::zeros();
        let cruise = align_case(&case(&Cruise, bg, 11, 0.5));
        assert!(
            matches!(
                cruise,
                Err(AlignError::Scale { .. } | AlignError::Singular(_))
            ),
            "{cruise:?}"
        );
        let turn = align_case(&case(&Turn(0.4), bg, 11, 0.5));
        assert!(turn.is_err(), "{turn:?}");
        let c = case(&flight(), bg, 11, 0.5);
        assert_eq!(
            align(
                &c.frames[..2],
                &c.imu,
                &t_b_c(),
                &PreintegrationParams::default(),
                &AlignParams::default()
            )
            .unwrap_err(),
            AlignError::TooFewFrames(2)
        );
        // A hover shows no parallax at all.
        let r = align_case(&case(&Turn(0.0), bg, 11, 0.5));
        assert!(matches!(r, Err(AlignError::Parallax { .. })), "{r:?}");
    }

    #[test]
    fn gyro_bias_from_exact_rotations() {
        let bg = Vector3::new(-0.03, 0.02, 0.01);
        let c = case(&flight(), bg, 6, 0.0);
        let pre: Vec<_> = c
            .frames
            .windows(2)
            .map(|w| {
                Preintegration::new(
                    &c.imu,
                    w[0].t_ns,
                    w[1].t_ns,
                    ImuBias::default(),
                    PreintegrationParams::default(),
                )
                .unwrap()
            })
            .collect();
        let rot: Vec<_> = c.truth.iter().map(|s| s.rotation).collect();
        assert!((gyro_bias(&rot, &pre).unwrap() - bg).norm() < 2e-4);
    }
}
