//! `[frontend]`: where the front end runs and the tracker's parameters, and the checks of its
//! keys. The section's keys are flat (`window_px`, `quality_level`, ...) while
//! [`TrackerParams`] nests the corner detector's and the KLT's settings, so the section is read
//! straight into the tracker's own types through one table of key -> field (`section_keys!`)
//! instead of a flat copy of every field.

use std::fmt;
use std::ops::Deref;

use serde::de::{self, MapAccess, Visitor};
use serde::ser::SerializeStruct;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use super::TrackerParams;
use super::klt::MAX_WINDOW;

/// Which implementation runs a GPU-capable stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Backend {
    Cpu,
    Gpu,
    /// The GPU when one is usable, else the CPU.
    Auto,
}

/// `[frontend]`: Shi-Tomasi + pyramidal KLT (defaults are VINS-Fusion's tracker settings).
/// Reads of the tracker's keys (`cfg.frontend.stereo`) go through to [`TrackerParams`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrontendConfig {
    /// Where the front end runs: `cpu`, `gpu` (wgpu: pyramids, corner response + NMS, KLT) or
    /// `auto` (GPU when an adapter opens).
    pub backend: Backend,
    /// Everything else in the section.
    pub tracker: TrackerParams,
}

impl Default for FrontendConfig {
    fn default() -> Self {
        FrontendConfig {
            backend: Backend::Cpu,
            tracker: TrackerParams::default(),
        }
    }
}

impl Deref for FrontendConfig {
    type Target = TrackerParams;

    fn deref(&self) -> &TrackerParams {
        &self.tracker
    }
}

/// The section's keys, in the order config.toml lists them, each with the field of
/// [`FrontendConfig`] it sets; generates the key list and both serde directions from it.
macro_rules! section_keys {
    ($($key:ident => $($field:ident).+;)+) => {
        /// Every key of the section (unknown keys are refused with this list).
        const KEYS: &[&str] = &[$(stringify!($key)),+];

        /// A key of the section, read by the parser: an unknown one fails there, so the error
        /// points at its line.
        #[allow(non_camel_case_types)]
        enum Key {
            $($key),+
        }

        impl<'de> Deserialize<'de> for Key {
            fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Key, D::Error> {
                struct Name;
                impl Visitor<'_> for Name {
                    type Value = Key;

                    fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                        f.write_str("field identifier")
                    }

                    fn visit_str<E: de::Error>(self, v: &str) -> Result<Key, E> {
                        match v {
                            $(stringify!($key) => Ok(Key::$key),)+
                            _ => Err(E::unknown_field(v, KEYS)),
                        }
                    }
                }
                d.deserialize_identifier(Name)
            }
        }

        impl FrontendConfig {
            /// Reads the value of `key` into its field.
            fn read<'de, A: MapAccess<'de>>(&mut self, key: Key, map: &mut A) -> Result<(), A::Error> {
                match key {
                    $(Key::$key => self.$($field).+ = map.next_value()?,)+
                }
                Ok(())
            }
        }

        impl Serialize for FrontendConfig {
            fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
                let mut t = s.serialize_struct("FrontendConfig", KEYS.len())?;
                $(t.serialize_field(stringify!($key), &self.$($field).+)?;)+
                t.end()
            }
        }
    };
}

section_keys! {
    backend => backend;
    max_features => tracker.max_features;
    min_distance_px => tracker.detect.min_distance;
    quality_level => tracker.detect.quality_level;
    grid => tracker.detect.grid;
    window_px => tracker.klt.window;
    pyramid_levels => tracker.klt.levels;
    max_iterations => tracker.klt.max_iterations;
    epsilon_px => tracker.klt.epsilon;
    fb_threshold_px => tracker.fb_threshold_px;
    ransac_threshold_px => tracker.ransac_threshold_px;
    ransac_iterations => tracker.ransac_iterations;
    epipolar_threshold_px => tracker.epipolar_threshold_px;
    stereo => tracker.stereo;
    reject_ambiguous_stereo => tracker.reject_ambiguous_stereo;
    anchor_max_px => tracker.anchor_max_px;
}

impl<'de> Deserialize<'de> for FrontendConfig {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        /// Missing keys keep their defaults.
        struct Section;
        impl<'de> Visitor<'de> for Section {
            type Value = FrontendConfig;

            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("struct FrontendConfig")
            }

            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<FrontendConfig, A::Error> {
                let mut c = FrontendConfig::default();
                while let Some(key) = map.next_key::<Key>()? {
                    c.read(key, &mut map)?;
                }
                Ok(c)
            }
        }
        d.deserialize_struct("FrontendConfig", KEYS, Section)
    }
}

impl FrontendConfig {
    /// The tracker's parameters.
    pub fn tracker_params(&self) -> TrackerParams {
        self.tracker
    }

    /// The first key with a value the tracker cannot work with, and why.
    pub fn invalid(&self) -> Option<(&'static str, String)> {
        let bad = |key, msg: &str| Some((key, msg.to_string()));
        let (t, detect, klt) = (&self.tracker, &self.tracker.detect, &self.tracker.klt);
        if klt.window < 3 || klt.window > MAX_WINDOW || klt.window % 2 == 0 {
            return bad("frontend.window_px", "must be odd, between 3 and 31");
        }
        if klt.levels > 6 {
            return bad("frontend.pyramid_levels", "must be at most 6");
        }
        if t.max_features == 0 || klt.max_iterations == 0 {
            return bad(
                "frontend.max_features",
                "and frontend.max_iterations must be positive",
            );
        }
        if !(detect.quality_level > 0.0 && detect.quality_level < 1.0) {
            return bad("frontend.quality_level", "must be in (0, 1)");
        }
        if detect.grid.0 == 0 || detect.grid.1 == 0 {
            return bad("frontend.grid", "needs positive [columns, rows]");
        }
        if !(detect.min_distance >= 0.0 && klt.epsilon > 0.0 && t.fb_threshold_px > 0.0) {
            return bad(
                "frontend.min_distance_px",
                "epsilon_px and fb_threshold_px must be positive",
            );
        }
        if !(t.ransac_threshold_px >= 0.0 && t.epipolar_threshold_px > 0.0) {
            return bad(
                "frontend.ransac_threshold_px",
                "must be >= 0 and epipolar_threshold_px > 0",
            );
        }
        if !(t.anchor_max_px.is_finite() && t.anchor_max_px >= 0.0) {
            return bad(
                "frontend.anchor_max_px",
                "must be >= 0 (0 disables drift correction)",
            );
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn parse(text: &str) -> Result<FrontendConfig, toml::de::Error> {
        toml::from_str(text)
    }

    #[test]
    fn keys_land_in_the_tracker_fields() {
        let c = parse(
            "backend = \"auto\"\nmin_distance_px = 12.5\ngrid = [4, 3]\nwindow_px = 15\n\
             pyramid_levels = 2\nepsilon_px = 0.02\nstereo = false\n",
        )
        .unwrap();
        assert_eq!(c.backend, Backend::Auto);
        assert_eq!(c.detect.min_distance, 12.5);
        assert_eq!(c.detect.grid, (4, 3));
        assert_eq!((c.klt.window, c.klt.levels, c.klt.epsilon), (15, 2, 0.02));
        assert!(!c.stereo);
        // Keys not in the section keep the tracker's defaults.
        let d = TrackerParams::default();
        assert_eq!(
            (c.detect.border, c.klt.min_eigen),
            (d.detect.border, d.klt.min_eigen)
        );
        assert_eq!(parse("").unwrap(), FrontendConfig::default());
    }

    #[test]
    fn unknown_keys_are_refused_where_they_are() {
        let e = parse("max_features = 10\nborder = 3\n")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("unknown field `border`") && e.contains("line 2"),
            "{e}"
        );
        let e = parse("grid = 3\n").unwrap_err().to_string();
        assert!(e.contains("line 1"), "{e}");
    }

    #[test]
    fn serialises_to_the_same_keys() {
        let mut c = FrontendConfig::default();
        c.tracker.klt.window = 9;
        c.backend = Backend::Gpu;
        let text = toml::to_string(&c).unwrap();
        assert!(text.contains("window_px = 9"), "{text}");
        assert_eq!(parse(&text).unwrap(), c);
    }
}
