//! Following the target: where the vehicle should be, and when to ask PX4 for OFFBOARD.
//!
//! [`FollowController`] works in rpeod's world frame (z up, read as ENU); the link converts its
//! setpoints with [`setpoint_to_ned`] for SET_POSITION_TARGET_LOCAL_NED. Every step:
//!
//! 1. the goal is the point `standoff_m` from the target horizontally, on the side the vehicle
//!    is on now, `height_m` above the target's centre; yaw faces the target;
//! 2. without a tracked target (never seen, or lost) the goal is to hold: the position where
//!    the target was lost (or the vehicle's position when it never was seen);
//! 3. the setpoint moves toward the goal by at most `max_speed_mps * dt` and is clamped into
//!    the geofence box;
//! 4. on the ground (PX4's land detector, or not known to be flying) the vehicle is never
//!    commanded up: the setpoint is the vehicle's own position, not clamped into the fence
//!    (which would lift a vehicle standing below its floor), unless `takeoff_height_m` > 0 and
//!    the target is tracked: then the point that far above where the take-off began.
//!
//! When to ask PX4 to fly these setpoints is [`super::offboard`]'s job.

use nalgebra::Vector3;

use super::config::FollowConfig;

/// A position + yaw setpoint in the world frame (z up); yaw about z from the x axis, rad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Setpoint {
    pub position: Vector3<f64>,
    pub yaw: f64,
    /// True when holding (no tracked target), false when following.
    pub holding: bool,
}

/// Converts a world (ENU) setpoint to PX4's local NED position and yaw (0 = north, clockwise).
/// `yaw` is the heading of the body's forward (FLU x) axis.
pub fn setpoint_to_ned(s: &Setpoint) -> (Vector3<f64>, f64) {
    let p = super::frames::enu_to_ned(&s.position);
    let yaw = std::f64::consts::FRAC_PI_2 - s.yaw;
    (p, wrap_pi(yaw))
}

/// Wraps an angle into (-pi, pi].
pub fn wrap_pi(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let mut a = a % t;
    if a <= -std::f64::consts::PI {
        a += t;
    } else if a > std::f64::consts::PI {
        a -= t;
    }
    a
}

/// The follow controller.
#[derive(Debug, Clone)]
pub struct FollowController {
    cfg: FollowConfig,
    setpoint: Option<Setpoint>,
    hold: Option<Vector3<f64>>,
    /// Where the take-off began (on the ground, `takeoff_height_m` > 0, target tracked).
    takeoff: Option<Vector3<f64>>,
}

impl FollowController {
    pub fn new(cfg: FollowConfig) -> Self {
        FollowController {
            cfg,
            setpoint: None,
            hold: None,
            takeoff: None,
        }
    }

    fn clamp_fence(&self, p: Vector3<f64>) -> Vector3<f64> {
        let (lo, hi) = (self.cfg.geofence_min, self.cfg.geofence_max);
        Vector3::from_fn(|i, _| p[i].clamp(lo[i], hi[i]))
    }

    /// One step of `dt_s` seconds. `vehicle` is the body position and heading (yaw of FLU x,
    /// world frame); `target` the tracked target's position when the track is alive;
    /// `on_ground` whether the vehicle stands on the ground (or is not known to fly).
    pub fn step(
        &mut self,
        dt_s: f64,
        vehicle: (Vector3<f64>, f64),
        target: Option<Vector3<f64>>,
        on_ground: bool,
    ) -> Setpoint {
        let (pv, vehicle_yaw) = vehicle;
        if on_ground {
            return self.ground_step(dt_s, vehicle, target.is_some());
        }
        self.takeoff = None;
        let prev = self.setpoint.unwrap_or(Setpoint {
            position: self.clamp_fence(pv),
            yaw: vehicle_yaw,
            holding: true,
        });
        let (goal, yaw, holding) = match target {
            Some(pt) => {
                self.hold = None;
                let mut d = pv - pt;
                d.z = 0.0;
                let dir = if d.norm() > 1e-3 {
                    d.normalize()
                } else {
                    // Right above the target: keep the side the setpoint is on.
                    let mut e = prev.position - pt;
                    e.z = 0.0;
                    if e.norm() > 1e-3 {
                        e.normalize()
                    } else {
                        Vector3::x()
                    }
                };
                let goal = pt + dir * self.cfg.standoff_m + Vector3::z() * self.cfg.height_m;
                let to = pt - goal;
                (goal, to.y.atan2(to.x), false)
            }
            None => {
                // Lost now (or never seen): hold where the setpoint is.
                let h = *self.hold.get_or_insert(prev.position);
                (h, prev.yaw, true)
            }
        };
        let step = goal - prev.position;
        let max = self.cfg.max_speed_mps * dt_s.max(0.0);
        let moved = if step.norm() > max {
            prev.position + step * (max / step.norm())
        } else {
            goal
        };
        let s = Setpoint {
            position: self.clamp_fence(moved),
            yaw,
            holding,
        };
        self.setpoint = Some(s);
        s
    }

    /// On the ground: where the vehicle is, or (take-off configured, target tracked) toward
    /// the take-off height above where the take-off began, no higher than the fence's top.
    fn ground_step(&mut self, dt_s: f64, vehicle: (Vector3<f64>, f64), tracked: bool) -> Setpoint {
        let (pv, yaw) = vehicle;
        self.hold = None;
        let h = self.cfg.takeoff_height_m;
        let s = if h > 0.0 && tracked {
            let origin = *self.takeoff.get_or_insert(pv);
            let mut goal = origin + Vector3::z() * h;
            goal.z = goal.z.min(self.cfg.geofence_max[2]).max(pv.z);
            let prev = self.setpoint.map_or(pv, |s| s.position);
            let step = goal - prev;
            let max = self.cfg.max_speed_mps * dt_s.max(0.0);
            let position = if step.norm() > max {
                prev + step * (max / step.norm())
            } else {
                goal
            };
            Setpoint {
                position,
                yaw,
                holding: false,
            }
        } else {
            self.takeoff = None;
            Setpoint {
                position: pv,
                yaw,
                holding: true,
            }
        };
        self.setpoint = Some(s);
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cfg() -> FollowConfig {
        FollowConfig {
            enabled: true,
            standoff_m: 2.0,
            height_m: 1.0,
            max_speed_mps: 1.0,
            geofence_min: [-5.0, -5.0, 0.5],
            geofence_max: [5.0, 5.0, 3.0],
            ..FollowConfig::default()
        }
    }

    #[test]
    fn converges_to_the_standoff_facing_the_target() {
        let mut c = FollowController::new(cfg());
        let target = Vector3::new(1.0, 1.0, 0.6);
        let vehicle = Vector3::new(4.0, 1.0, 1.5);
        let mut s = c.step(0.05, (vehicle, 0.0), Some(target), false);
        assert!(!s.holding);
        // The first step moves at most max_speed * dt from the vehicle.
        assert!((s.position - vehicle).norm() <= 0.05 + 1e-9);
        for _ in 0..200 {
            s = c.step(0.05, (vehicle, 0.0), Some(target), false);
        }
        assert!(
            (s.position - Vector3::new(3.0, 1.0, 1.6)).norm() < 1e-9,
            "{s:?}"
        );
        // Facing the target: -x in the world.
        assert!((wrap_pi(s.yaw - std::f64::consts::PI)).abs() < 1e-9);
        // In NED: north = world y, east = world x; yaw -90 deg (facing west).
        let (p, yaw) = setpoint_to_ned(&s);
        assert!((p - Vector3::new(1.0, 3.0, -1.6)).norm() < 1e-9);
        assert!((yaw + std::f64::consts::FRAC_PI_2).abs() < 1e-9, "{yaw}");
    }

    #[test]
    fn speed_limit_geofence_and_hold() {
        let mut c = FollowController::new(cfg());
        let vehicle = Vector3::new(0.0, 0.0, 1.0);
        // A target far outside the fence: the setpoint stops at the fence, 1 m/s on the way.
        let far = Vector3::new(20.0, 0.0, 0.0);
        let mut last = vehicle;
        for _ in 0..400 {
            let s = c.step(0.1, (vehicle, 0.0), Some(far), false);
            assert!((s.position - last).norm() <= 0.1 + 1e-9);
            last = s.position;
        }
        assert!((last - Vector3::new(5.0, 0.0, 1.0)).norm() < 1e-9, "{last}");
        // Lost: holds where it was, whatever the vehicle does.
        for _ in 0..10 {
            let s = c.step(0.1, (Vector3::new(-3.0, 2.0, 1.0), 1.0), None, false);
            assert!(s.holding);
            assert!((s.position - last).norm() < 1e-12);
        }
        // Never seen: holds at the vehicle (inside the fence).
        let mut c = FollowController::new(cfg());
        let s = c.step(0.1, (Vector3::new(9.0, 0.0, 0.0), 0.3), None, false);
        assert!(s.holding && (s.position - Vector3::new(5.0, 0.0, 0.5)).norm() < 1e-12);
        assert_eq!(s.yaw, 0.3);
    }

    #[test]
    fn on_the_ground_never_up_unless_a_takeoff_height_is_set() {
        // Standing below the fence's floor (z 0.5), outside it in x: the setpoint stays on the
        // vehicle, target or not.
        let ground = Vector3::new(7.0, 1.0, 0.02);
        let target = Some(Vector3::new(1.0, 1.0, 0.6));
        let mut c = FollowController::new(cfg());
        for k in 0..100 {
            let s = c.step(
                0.05,
                (ground, 0.2),
                if k % 2 == 0 { target } else { None },
                true,
            );
            assert_eq!(s.position, ground);
            assert!(s.holding);
        }
        // In the air, the same vehicle is brought into the fence.
        let s = c.step(0.05, (ground, 0.2), None, false);
        assert!(s.position.z > ground.z);
        // Take-off configured: with a target, up to that height at the speed limit, straight
        // above the start; without one, nothing.
        let mut tc = cfg();
        tc.takeoff_height_m = 1.5;
        let mut c = FollowController::new(tc);
        assert_eq!(c.step(0.05, (ground, 0.2), None, true).position, ground);
        let mut last = ground;
        for _ in 0..100 {
            let s = c.step(0.1, (ground, 0.2), target, true);
            assert!((s.position - last).norm() <= 0.1 + 1e-9);
            assert_eq!((s.position.x, s.position.y), (ground.x, ground.y));
            last = s.position;
        }
        assert!((last.z - (ground.z + 1.5)).abs() < 1e-9, "{last}");
        // Capped at the fence's top.
        let mut tc = cfg();
        tc.takeoff_height_m = 3.0;
        let mut c = FollowController::new(tc);
        let mut s = c.step(0.1, (ground, 0.0), target, true);
        for _ in 0..100 {
            s = c.step(0.1, (ground, 0.0), target, true);
        }
        assert!((s.position.z - 3.0).abs() < 1e-9);
    }
}
