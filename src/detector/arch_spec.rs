//! The architecture spec (`data/yznet.toml`): YZNet's layer table and the detection graphs built
//! on it, as typed, validated data.
//!
//! The table lives in a data file rather than in code so a changed module list (the paper's
//! ablations, a wider tiny form) needs no rebuild; the default copy is embedded in the binary so
//! `--arch` works from any directory.

use std::collections::BTreeMap;
use std::path::Path;

use serde::Deserialize;

use super::DetectorError;

/// The spec shipped with the crate.
pub const DEFAULT_SPEC: &str = include_str!("../../data/yznet.toml");

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArchSpec {
    pub backbone: BackboneSpec,
    pub classifier: ClassifierSpec,
    /// Detection graphs by name (`yznet-yolov5`, `yznet-yolov5-tiny`).
    pub graphs: BTreeMap<String, DetectGraphSpec>,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BackboneSpec {
    /// Square input of the classifier form.
    pub input: usize,
    /// Expanded and squeeze widths are rounded to multiples of this (MobileNet's 8).
    pub channel_divisor: usize,
    /// Squeeze-and-excitation reduction of the hidden width.
    pub se_reduction: usize,
    pub stem: StemSpec,
    pub modules: Vec<ModuleSpec>,
    /// Output channels of the 1x1 convolution after the last module.
    pub head_conv: usize,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StemSpec {
    pub out: usize,
    pub kernel: usize,
    pub stride: usize,
}

/// One reflection residual module: `(kernel, expansion, out channels, stride)`.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModuleSpec {
    pub kernel: usize,
    pub expansion: f64,
    pub out: usize,
    pub stride: usize,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClassifierSpec {
    pub fc: usize,
    pub classes: usize,
}

#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DetectGraphSpec {
    /// Backbone layers (`stem`, `m1`.., `head_conv`) feeding the neck at strides 8, 16, 32.
    pub taps: [String; 3],
    pub width_multiple: f64,
    pub depth_multiple: f64,
    pub classes: usize,
    /// Per scale, anchor `(w, h)` pairs in input pixels.
    pub anchors: [Vec<f64>; 3],
}

impl ArchSpec {
    /// Parses and validates a spec; `origin` names it in errors.
    pub fn parse(text: &str, origin: &str) -> Result<ArchSpec, DetectorError> {
        let spec: ArchSpec = toml::from_str(text).map_err(|e| DetectorError::Spec {
            origin: origin.into(),
            reason: e.to_string(),
        })?;
        spec.validate().map_err(|reason| DetectorError::Spec {
            origin: origin.into(),
            reason,
        })?;
        Ok(spec)
    }

    pub fn load(path: &Path) -> Result<ArchSpec, DetectorError> {
        let text = std::fs::read_to_string(path).map_err(|e| DetectorError::Io {
            path: path.display().to_string(),
            source: e,
        })?;
        ArchSpec::parse(&text, &path.display().to_string())
    }

    /// The embedded `data/yznet.toml`.
    pub fn builtin() -> ArchSpec {
        ArchSpec::parse(DEFAULT_SPEC, "data/yznet.toml").expect("the embedded spec is valid")
    }

    /// Names of the backbone layers a tap may name, in order.
    pub fn layer_names(&self) -> Vec<String> {
        let mut v = vec!["stem".to_string()];
        v.extend((1..=self.backbone.modules.len()).map(|i| format!("m{i}")));
        v.push("head_conv".into());
        v
    }

    /// Cumulative stride after each layer of [`ArchSpec::layer_names`].
    pub fn layer_strides(&self) -> Vec<usize> {
        let b = &self.backbone;
        let mut s = b.stem.stride;
        let mut v = vec![s];
        for m in &b.modules {
            s *= m.stride;
            v.push(s);
        }
        v.push(s);
        v
    }

    fn validate(&self) -> Result<(), String> {
        let b = &self.backbone;
        let positive = |what: &str, v: usize| {
            if v == 0 {
                Err(format!("{what} must be positive"))
            } else {
                Ok(())
            }
        };
        positive("backbone.input", b.input)?;
        positive("backbone.channel_divisor", b.channel_divisor)?;
        positive("backbone.se_reduction", b.se_reduction)?;
        positive("backbone.stem.out", b.stem.out)?;
        positive("backbone.head_conv", b.head_conv)?;
        positive("classifier.fc", self.classifier.fc)?;
        positive("classifier.classes", self.classifier.classes)?;
        if b.stem.kernel % 2 == 0 || !(1..=2).contains(&b.stem.stride) {
            return Err("backbone.stem: kernel must be odd and stride 1 or 2".into());
        }
        if b.modules.is_empty() {
            return Err("backbone.modules is empty".into());
        }
        for (i, m) in b.modules.iter().enumerate() {
            let at = format!("backbone.modules[{i}] (m{})", i + 1);
            if m.kernel % 2 == 0 || m.kernel > 11 {
                return Err(format!("{at}: kernel {} must be odd and <= 11", m.kernel));
            }
            if !(1..=2).contains(&m.stride) {
                return Err(format!("{at}: stride {} must be 1 or 2", m.stride));
            }
            if !(m.expansion.is_finite() && (1.0..=16.0).contains(&m.expansion)) {
                return Err(format!(
                    "{at}: expansion {} must be in [1, 16]",
                    m.expansion
                ));
            }
            positive(&format!("{at}: out"), m.out)?;
        }
        let names = self.layer_names();
        let strides = self.layer_strides();
        for (name, g) in &self.graphs {
            let at = format!("graphs.{name}");
            for (tap, want) in g.taps.iter().zip([8, 16, 32]) {
                let Some(i) = names.iter().position(|n| n == tap) else {
                    return Err(format!(
                        "{at}: tap `{tap}` is not a backbone layer ({})",
                        names.join(", ")
                    ));
                };
                if strides[i] != want {
                    return Err(format!(
                        "{at}: tap `{tap}` is at stride {}, expected {want}",
                        strides[i]
                    ));
                }
            }
            for (what, v) in [("width", g.width_multiple), ("depth", g.depth_multiple)] {
                if !(v.is_finite() && v > 0.0 && v <= 4.0) {
                    return Err(format!("{at}: {what}_multiple {v} must be in (0, 4]"));
                }
            }
            positive(&format!("{at}.classes"), g.classes)?;
            let na = g.anchors[0].len();
            if na == 0
                || na % 2 != 0
                || g.anchors.iter().any(|a| a.len() != na)
                || g.anchors
                    .iter()
                    .flatten()
                    .any(|&v| !(v.is_finite() && v > 0.0))
            {
                return Err(format!(
                    "{at}.anchors: three equal, non-empty lists of positive (w, h) pairs"
                ));
            }
        }
        Ok(())
    }
}
