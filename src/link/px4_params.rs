//! The PX4 parameters safe follow relies on, read at start (PARAM_REQUEST_READ, resent until a
//! PARAM_VALUE answers) and checked; an unsafe value is a warning naming the parameter, the
//! value and the fix (the service still runs: odometry alone does not need them).
//!
//! Meanings from PX4's own parameter definitions (PX4-Autopilot `main`):
//! - `EKF2_EV_CTRL` (`src/modules/ekf2/params_external_vision.yaml`): bitmask of the external
//!   vision data EKF2 fuses, bit 0 horizontal position, 1 vertical position, 2 3D velocity,
//!   3 yaw (default 0: nothing fused). Without horizontal position and yaw, PX4's local frame is
//!   not ours and our setpoints point elsewhere;
//! - `EKF2_HGT_REF` (`src/modules/ekf2/module.yaml`): the height reference, 0 barometric
//!   pressure, 1 GNSS (the default), 2 range sensor, 3 vision. Anything but vision lets PX4's
//!   height drift from ours, so setpoint heights mean something else;
//! - `EKF2_EV_QMIN` (`params_external_vision.yaml`, used in
//!   `src/modules/ekf2/EKF/aid_sources/external_vision/ev_control.cpp` as
//!   `quality_sufficient = (ev_quality_minimum <= 0) || (quality >= ev_quality_minimum)`): at 0
//!   (the default) the quality is not looked at and a failing estimate is still fused; 1 makes
//!   PX4 drop our `-1` (failed) and `0` (unknown);
//! - `COM_OF_LOSS_T` (`src/modules/commander/commander_params.c`, s, default 1, 0..60): how long
//!   PX4 waits without setpoints before its offboard-loss action. Our last word when the
//!   estimate is lost is to stop the setpoints, so this is how long the vehicle goes on after;
//! - `COM_OBL_RC_ACT` (`commander_params.c`, default 0): that action, 0 Position mode,
//!   1 Altitude mode, 2 Stabilized (named Manual before PX4 1.14), 3 Return mode, 4 Land mode,
//!   5 Hold mode, 6 Terminate, 7 Disarm. Only Land and Hold keep an unattended vehicle in the
//!   air safely: 0..2 hand it to RC sticks nobody may hold, Return needs a global position a
//!   vision-only vehicle lacks, 6 and 7 drop it. (Older PX4 (<= 1.13) chose between
//!   `COM_OBL_ACT` without RC and `COM_OBL_RC_ACT` with RC, and numbered 0..5 the same way.)

use std::collections::BTreeMap;

/// The parameters read at start.
pub const FOLLOW_PARAMS: [&str; 5] = [
    "EKF2_EV_CTRL",
    "EKF2_HGT_REF",
    "EKF2_EV_QMIN",
    "COM_OF_LOSS_T",
    "COM_OBL_RC_ACT",
];

/// The longest `COM_OF_LOSS_T` called safe, s.
pub const MAX_OFFBOARD_LOSS_S: f64 = 2.0;

/// Requests each parameter until answered (at most `MAX_TRIES` times, `RETRY_S` apart) and
/// checks the answers.
#[derive(Debug, Clone, Default)]
pub struct ParamReader {
    values: BTreeMap<String, f64>,
    warnings: Vec<String>,
    last_sent: Option<f64>,
    tries: u32,
}

const MAX_TRIES: u32 = 5;
const RETRY_S: f64 = 1.0;

impl ParamReader {
    pub fn new() -> Self {
        Self::default()
    }

    /// The parameters to request now (none until `RETRY_S` after the last requests, none once
    /// all are answered or after `MAX_TRIES` rounds).
    pub fn poll(&mut self, now: f64) -> Vec<&'static str> {
        if self.tries >= MAX_TRIES || self.last_sent.is_some_and(|t| now - t < RETRY_S) {
            return Vec::new();
        }
        let missing: Vec<&'static str> = FOLLOW_PARAMS
            .into_iter()
            .filter(|p| !self.values.contains_key(*p))
            .collect();
        if !missing.is_empty() {
            self.last_sent = Some(now);
            self.tries += 1;
            if self.tries == MAX_TRIES {
                tracing::warn!(
                    "PX4 did not answer for {}: follow safety settings unchecked",
                    missing.join(", ")
                );
            }
        }
        missing
    }

    /// A PARAM_VALUE arrived; the first answer of each parameter is checked (and warned about).
    pub fn take(&mut self, name: &str, value: f64) {
        let Some(&p) = FOLLOW_PARAMS.iter().find(|p| **p == name) else {
            return;
        };
        if self.values.insert(p.to_string(), value).is_some() {
            return;
        }
        match check(p, value) {
            Some(w) => {
                tracing::warn!("PX4 {p} = {value}: {w}");
                self.warnings.push(format!("{p} = {value}: {w}"));
            }
            None => tracing::info!("PX4 {p} = {value}"),
        }
    }

    /// The values read so far.
    pub fn values(&self) -> &BTreeMap<String, f64> {
        &self.values
    }

    /// The warnings given so far.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }
}

/// Why `value` of parameter `name` makes follow unsafe, or None when it is fine.
pub fn check(name: &str, value: f64) -> Option<&'static str> {
    match name {
        "EKF2_EV_CTRL" => {
            let bits = value as i64;
            (bits & 0b1 == 0 || bits & 0b1000 == 0).then_some(
                "EKF2 does not fuse our horizontal position and yaw (bits 0 and 3): its local frame \
                 is not ours, setpoints would point elsewhere (set 15, or at least 9)",
            )
        }
        "EKF2_HGT_REF" => (value as i64 != 3).then_some(
            "EKF2's height reference is not vision (3): its height drifts from ours, setpoint \
             heights mean something else",
        ),
        "EKF2_EV_QMIN" => (value < 1.0)
            .then_some("EKF2 ignores ODOMETRY quality: a failing estimate is still fused (set 1)"),
        "COM_OF_LOSS_T" => (!(0.0..=MAX_OFFBOARD_LOSS_S).contains(&value)).then_some(
            "PX4 flies on this long after our setpoints stop before its offboard-loss action \
             (COM_OBL_RC_ACT): keep it at most 2 s",
        ),
        "COM_OBL_RC_ACT" => match value as i64 {
            4 | 5 => None,
            0..=2 => Some(
                "PX4's offboard-loss action hands the vehicle to the RC sticks (Position, Altitude \
                 or Stabilized): unsafe without a pilot holding them (set 4 Land or 5 Hold)",
            ),
            3 => Some(
                "PX4's offboard-loss action is Return, which needs a global position a vision-only \
                 vehicle does not have (set 4 Land or 5 Hold)",
            ),
            6 | 7 => Some(
                "PX4's offboard-loss action terminates or disarms in the air: the vehicle falls \
                 (set 4 Land or 5 Hold)",
            ),
            _ => Some("not an offboard-loss action this PX4 documents (set 4 Land or 5 Hold)"),
        },
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checks_name_the_unsafe_settings() {
        assert!(check("EKF2_EV_CTRL", 15.0).is_none());
        assert!(check("EKF2_EV_CTRL", 9.0).is_none());
        assert!(check("EKF2_EV_CTRL", 7.0).is_some(), "no yaw");
        assert!(check("EKF2_EV_CTRL", 8.0).is_some(), "no position");
        assert!(check("EKF2_HGT_REF", 3.0).is_none());
        assert!(check("EKF2_HGT_REF", 0.0).is_some());
        assert!(check("EKF2_EV_QMIN", 1.0).is_none());
        assert!(check("EKF2_EV_QMIN", 0.0).is_some());
        assert!(check("COM_OF_LOSS_T", 1.0).is_none());
        assert!(check("COM_OF_LOSS_T", 5.0).is_some());
        assert!(check("COM_OBL_RC_ACT", 4.0).is_none(), "Land");
        assert!(check("COM_OBL_RC_ACT", 5.0).is_none(), "Hold");
        for unsafe_action in [0.0, 1.0, 2.0, 3.0, 6.0, 7.0, 8.0, -1.0] {
            assert!(
                check("COM_OBL_RC_ACT", unsafe_action).is_some(),
                "{unsafe_action}"
            );
        }
        assert!(check("SOMETHING_ELSE", 0.0).is_none());
    }

    #[test]
    fn requests_until_answered_then_stops() {
        let mut r = ParamReader::new();
        assert_eq!(r.poll(0.0).len(), 5);
        assert!(r.poll(0.5).is_empty(), "not before the retry time");
        r.take("EKF2_EV_CTRL", 15.0);
        r.take("EKF2_EV_QMIN", 0.0);
        r.take("NOT_OURS", 1.0);
        assert_eq!(
            r.poll(1.0),
            vec!["EKF2_HGT_REF", "COM_OF_LOSS_T", "COM_OBL_RC_ACT"]
        );
        r.take("EKF2_HGT_REF", 3.0);
        r.take("COM_OF_LOSS_T", 1.0);
        r.take("COM_OBL_RC_ACT", 4.0);
        assert!(r.poll(3.0).is_empty());
        assert_eq!(r.values().len(), 5);
        assert_eq!(r.warnings().len(), 1);
        assert!(r.warnings()[0].starts_with("EKF2_EV_QMIN = 0"));
        // A repeated answer is not warned about again.
        r.take("EKF2_EV_QMIN", 0.0);
        assert_eq!(r.warnings().len(), 1);
        // Never answered: at most five rounds.
        let mut r = ParamReader::new();
        let rounds = (0..20).filter(|k| !r.poll(*k as f64).is_empty()).count();
        assert_eq!(rounds, 5);
    }
}
