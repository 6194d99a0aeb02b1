//! The landmark store: inverse-depth points anchored in the cam0 frame of their first
//! observation in the window, their observations (with the image velocities the time offset
//! needs), triangulation, and re-anchoring when a frame leaves.

use nalgebra::{Vector2, Vector3};

use crate::estimator::reprojection::shift_to_stamp;
use crate::geometry::rays::closest_point_scales;
use crate::measurement::FrameFeatures;

use super::SlidingWindow;

#[derive(Debug, Clone, Copy)]
pub(super) struct Obs {
    pub(super) frame: u64,
    pub(super) cam: u8,
    pub(super) xy: Vector2<f64>,
    /// Image velocity of `xy`, 1/s (the online time offset's; see `online_calib`).
    pub(super) vel: Vector2<f64>,
}

#[derive(Debug, Clone)]
pub(super) struct Landmark {
    pub(super) id: u64,
    pub(super) anchor: u64,
    pub(super) bearing: Vector3<f64>,
    /// Inverse depth, 1/m; NaN until triangulated.
    pub(super) rho: f64,
    /// Observations other than the anchor's own cam0 one.
    pub(super) obs: Vec<Obs>,
    /// Image velocity of the anchor's bearing, 1/s (see [`Landmark::observe_velocity`]).
    pub(super) bearing_vel: Vector2<f64>,
    /// The last cam0 sighting: its frame, the front end's velocity there (backward difference)
    /// and whether it had one (not the feature's first sighting).
    pub(super) last_seq: u64,
    pub(super) last_u: Vector2<f64>,
    pub(super) last_valid: bool,
    /// A first sighting still waiting for the velocity two frames later.
    pub(super) first_fix: Option<u64>,
}

impl Landmark {
    pub(super) fn ready(&self) -> bool {
        self.rho.is_finite() && !self.obs.is_empty()
    }

    /// Velocities for the time offset, from the front end's backward differences `u_k =
    /// (x_k - x_{k-1}) / dt`, chosen never to contain the observation's own position noise (a
    /// velocity that does makes `x - td v` a blend towards the previous position, and the
    /// least-squares `td` drifts positive to average the noise): a sighting gets the central `(u_k + u_{k+1}) / 2 =
    /// (x_{k+1} - x_{k-1}) / 2 dt` once the next one comes, and a first sighting (no `u_k`)
    /// `u_{k+2}` two frames on (0 until then: it stays at its frame's time and does not inform
    /// `td`). The newest takes the previous sighting's `u_{k-1}` (1.5 frames old; with none, 0):
    /// on the simulated flights it beat 0, its own `u_k` (biased by the noise) and the linear
    /// extrapolation `2.5 u_{k-1} - 1.5 u_{k-2}` (BENCHMARKS.md, online calibration). `u` is the new cam0 sighting's at `seq`; returns
    /// the newest one's velocity.
    fn observe_velocity(&mut self, seq: u64, u: Vector2<f64>, valid: bool) -> Vector2<f64> {
        // The newest sighting: the previous one's velocity.
        let newest = if self.last_valid {
            self.last_u
        } else {
            Vector2::zeros()
        };
        if self.last_valid {
            self.set_velocity_at(self.last_seq, (self.last_u + u) * 0.5);
        } else {
            self.first_fix = Some(self.last_seq);
        }
        if let Some(f) = self.first_fix
            && f != self.last_seq
        {
            self.set_velocity_at(f, u);
            self.first_fix = None;
        }
        (self.last_seq, self.last_u, self.last_valid) = (seq, u, valid);
        newest
    }

    /// Sets the velocity of the sighting in frame `frame` (the anchor bearing or observations,
    /// cam1's twin included: it moves as cam0).
    fn set_velocity_at(&mut self, frame: u64, v: Vector2<f64>) {
        if self.anchor == frame {
            self.bearing_vel = v;
        }
        for o in self.obs.iter_mut().rev().take_while(|o| o.frame >= frame) {
            if o.frame == frame {
                o.vel = v;
            }
        }
    }
}

impl SlidingWindow {
    pub(super) fn add_observations(&mut self, ff: &FrameFeatures) {
        let seq = self.frames.last().expect("frame added").seq;
        let velocities = self.layout.time_offset;
        for o in ff.obs.iter().filter(|o| o.cam == 0) {
            let xy = Vector2::new(o.x, o.y);
            let u = Vector2::new(o.vx, o.vy);
            match self.index.get(&o.id) {
                Some(&k) => {
                    let l = &mut self.landmarks[k];
                    let vel = if velocities {
                        l.observe_velocity(seq, u, o.track_len > 1)
                    } else {
                        u
                    };
                    l.obs.push(Obs {
                        frame: seq,
                        cam: 0,
                        xy,
                        vel,
                    })
                }
                None => {
                    self.index.insert(o.id, self.landmarks.len());
                    // Room for a cam0 and a cam1 observation in every frame of the window.
                    let obs = self
                        .spare_obs
                        .pop()
                        .unwrap_or_else(|| Vec::with_capacity(2 * (self.params.window_size + 1)));
                    self.landmarks.push(Landmark {
                        id: o.id,
                        anchor: seq,
                        bearing: Vector3::new(o.x, o.y, 1.0),
                        rho: f64::NAN,
                        obs,
                        bearing_vel: u,
                        last_seq: seq,
                        last_u: u,
                        last_valid: o.track_len > 1,
                        first_fix: None,
                    });
                }
            }
        }
        if self.rig.t_b_c1.is_none() {
            return;
        }
        for o in ff.obs.iter().filter(|o| o.cam == 1) {
            if let Some(&k) = self.index.get(&o.id) {
                let l = &mut self.landmarks[k];
                // cam1 is tracked by stereo only: it moves as its cam0 twin (`online_calib`).
                let vel = if l.anchor == seq {
                    l.bearing_vel
                } else {
                    l.obs
                        .iter()
                        .rev()
                        .find(|ob| ob.frame == seq && ob.cam == 0)
                        .map_or(Vector2::zeros(), |ob| ob.vel)
                };
                l.obs.push(Obs {
                    frame: seq,
                    cam: 1,
                    xy: Vector2::new(o.x, o.y),
                    vel,
                });
            }
        }
    }

    /// Camera centre and bearing (world frame) of an observation.
    fn ray(&self, slot: usize, cam: u8, xy: &Vector2<f64>) -> (Vector3<f64>, Vector3<f64>) {
        let f = &self.frames[slot];
        let t_w_c = f.state.pose() * self.rig.t_b_c(cam);
        let d = t_w_c.rotation * Vector3::new(xy.x, xy.y, 1.0);
        (t_w_c.translation.vector, d)
    }

    /// Triangulates landmarks without a depth: stereo in the anchor frame, else the widest
    /// baseline among the window's observations (the current pose estimates give the scale).
    pub(super) fn triangulate_new(&mut self) {
        let min_cos = self.params.min_triangulation_deg.to_radians().cos();
        let td = self.td_shift();
        for k in 0..self.landmarks.len() {
            let l = &self.landmarks[k];
            if l.rho.is_finite() || l.obs.is_empty() {
                continue;
            }
            let Some(a) = self.slot(l.anchor) else {
                continue;
            };
            let dtd = |s: usize| td.map(|t| t - self.frames[s].td());
            let (ca, da) = self.ray(a, 0, &bearing_at_stamp(l, dtd(a)).xy());
            let mut best: Option<(f64, f64)> = None; // (cos, depth)
            for o in &l.obs {
                let Some(s) = self.slot(o.frame) else {
                    continue;
                };
                let (cb, db) = self.ray(s, o.cam, &obs_at_stamp(o, dtd(s)));
                let cos = da.normalize().dot(&db.normalize());
                let stereo_pair = o.frame == l.anchor;
                if !stereo_pair && cos > min_cos {
                    continue;
                }
                if let Some((depth, _)) = closest_point_scales(&ca, &da, &cb, &db)
                    && best.is_none_or(|(c, _)| cos < c)
                {
                    best = Some((cos, depth));
                }
            }
            if let Some((_, depth)) = best
                && depth >= self.params.min_depth_m
                && depth <= self.params.max_depth_m
            {
                self.landmarks[k].rho = 1.0 / depth;
            }
        }
    }

    /// After frame `gone` left the window: its observations go, and landmarks anchored in it
    /// move to their next cam0 observation (depth carried over) or are removed.
    pub(super) fn reanchor(&mut self, gone: u64) {
        let mut k = 0;
        while k < self.landmarks.len() {
            let l = &self.landmarks[k];
            let keep = if l.anchor == gone {
                self.move_anchor(k)
            } else {
                self.landmarks[k].obs.retain(|o| o.frame != gone);
                true
            };
            if keep {
                k += 1;
            } else {
                let id = self.landmarks[k].id;
                self.index.remove(&id);
                let mut l = self.landmarks.swap_remove(k);
                l.obs.clear();
                self.spare_obs.push(l.obs);
                if let Some(moved) = self.landmarks.get(k) {
                    self.index.insert(moved.id, k);
                }
            }
        }
    }

    fn move_anchor(&mut self, k: usize) -> bool {
        let l = &self.landmarks[k];
        let gone = l.anchor;
        let Some(next) = l
            .obs
            .iter()
            .filter(|o| o.cam == 0 && o.frame != gone)
            .min_by_key(|o| o.frame)
            .copied()
        else {
            return false;
        };
        let Some(slot) = self.slot(next.frame) else {
            return false;
        };
        // Carry the depth over through the world point (the old anchor is still in the window).
        let rho = match self.slot(gone) {
            Some(a) if l.rho.is_finite() => {
                let t_w_ca = self.frames[a].state.pose() * self.rig.t_b_c0;
                let bearing = bearing_at_stamp(l, self.td_shift().map(|t| t - self.frames[a].td()));
                let p_w = t_w_ca * nalgebra::Point3::from(bearing / l.rho);
                let t_w_c = self.frames[slot].state.pose() * self.rig.t_b_c0;
                let p_c = t_w_c.inverse_transform_point(&p_w);
                (p_c.z > self.params.min_depth_m).then(|| 1.0 / p_c.z)
            }
            _ => None,
        };
        let l = &mut self.landmarks[k];
        l.anchor = next.frame;
        l.bearing = Vector3::new(next.xy.x, next.xy.y, 1.0);
        l.bearing_vel = next.vel;
        l.rho = rho.unwrap_or(f64::NAN);
        l.obs
            .retain(|o| o.frame != gone && !(o.frame == next.frame && o.cam == 0));
        true
    }
}

/// A landmark's anchor bearing at its frame's time: moved by `td - td_k` (`td` the current
/// estimate, `td_k` the frame's shift) when the time offset is on.
pub(super) fn bearing_at_stamp(l: &Landmark, td: Option<f64>) -> Vector3<f64> {
    match td {
        Some(td) => {
            let xy = shift_to_stamp(&l.bearing.xy(), &l.bearing_vel, td);
            Vector3::new(xy.x, xy.y, 1.0)
        }
        None => l.bearing,
    }
}

/// An observation at its frame's stamp (see [`bearing_at_stamp`]).
pub(super) fn obs_at_stamp(o: &Obs, td: Option<f64>) -> Vector2<f64> {
    match td {
        Some(td) => shift_to_stamp(&o.xy, &o.vel, td),
        None => o.xy,
    }
}
