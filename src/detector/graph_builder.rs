//! Builds ONNX graphs in memory (the `prost` structs of [`super::onnx`]) so architectures
//! described by a spec go through the same planner, fusions and kernels as exported models.
//!
//! The builder tracks each value's shape, so layers only name their input and output widths
//! it cannot infer, and it takes every parameter from a [`Weights`] source: seeded random values
//! (for parameter counts and latency before training) or a safetensors file.

use std::collections::{HashMap, HashSet};
use std::path::Path;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Uniform};

use super::DetectorError;
use super::onnx::{
    AttributeProto, Dimension, GraphProto, ModelProto, NodeProto, OperatorSetIdProto, TensorProto,
    TensorShapeProto, TypeProto, TypeProtoTensor, ValueInfoProto, data_type,
};

/// The opset the built graphs follow (Resize with `sizes`, Split with a `split` input,
/// HardSwish).
pub const OPSET: i64 = 17;

/// Where parameters come from.
pub enum Weights {
    /// Seeded random values: He-normal weights, small uniform biases.
    Random(Box<ChaCha8Rng>),
    /// Tensors by name from a safetensors file; every parameter must be present with its shape.
    File {
        origin: String,
        tensors: HashMap<String, (Vec<usize>, Vec<f32>)>,
        used: HashSet<String>,
    },
}

impl Weights {
    pub fn random(seed: u64) -> Weights {
        Weights::Random(Box::new(ChaCha8Rng::seed_from_u64(seed)))
    }

    /// Reads every tensor of a safetensors file (F32, F16, BF16 or F64, converted to f32).
    pub fn from_safetensors(path: &Path) -> Result<Weights, DetectorError> {
        let origin = path.display().to_string();
        let bytes = std::fs::read(path).map_err(|e| DetectorError::Io {
            path: origin.clone(),
            source: e,
        })?;
        let bad = |reason: String| DetectorError::Weights {
            origin: origin.clone(),
            reason,
        };
        let st = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| bad(format!("not a safetensors file ({e})")))?;
        let mut tensors = HashMap::new();
        for (name, view) in st.tensors() {
            let data = view.data();
            use safetensors::Dtype;
            let v: Vec<f32> = match view.dtype() {
                Dtype::F32 => data
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
                Dtype::F64 => data
                    .chunks_exact(8)
                    .map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes")) as f32)
                    .collect(),
                Dtype::F16 => data
                    .chunks_exact(2)
                    .map(|c| half::f16::from_le_bytes([c[0], c[1]]).to_f32())
                    .collect(),
                Dtype::BF16 => data
                    .chunks_exact(2)
                    .map(|c| half::bf16::from_le_bytes([c[0], c[1]]).to_f32())
                    .collect(),
                other => {
                    return Err(bad(format!(
                        "tensor `{name}` has dtype {other:?} (expected a float type)"
                    )));
                }
            };
            tensors.insert(name, (view.shape().to_vec(), v));
        }
        Ok(Weights::File {
            origin,
            tensors,
            used: HashSet::new(),
        })
    }

    /// The values of parameter `name` of `shape`; `fan_in` scales random weights.
    fn take(
        &mut self,
        name: &str,
        shape: &[usize],
        fan_in: usize,
        is_bias: bool,
    ) -> Result<Vec<f32>, DetectorError> {
        let n: usize = shape.iter().product();
        match self {
            Weights::Random(rng) => {
                if is_bias {
                    let u = Uniform::new_inclusive(-0.1f32, 0.1).expect("valid range");
                    Ok((0..n).map(|_| u.sample(rng.as_mut())).collect())
                } else {
                    let std = (2.0 / fan_in.max(1) as f32).sqrt();
                    let d = Normal::new(0.0f32, std).expect("positive std");
                    Ok((0..n).map(|_| d.sample(rng.as_mut())).collect())
                }
            }
            Weights::File {
                origin,
                tensors,
                used,
            } => {
                let (s, v) = tensors.get(name).ok_or_else(|| DetectorError::Weights {
                    origin: origin.clone(),
                    reason: format!("no tensor `{name}` (shape {shape:?})"),
                })?;
                // A bias may be stored as [c] or [c, 1, 1]: compare element counts and the
                // non-unit axes.
                let squeeze =
                    |s: &[usize]| s.iter().copied().filter(|&d| d != 1).collect::<Vec<_>>();
                if v.len() != n || squeeze(s) != squeeze(shape) {
                    return Err(DetectorError::Weights {
                        origin: origin.clone(),
                        reason: format!(
                            "tensor `{name}` has shape {s:?}, the graph needs {shape:?}"
                        ),
                    });
                }
                used.insert(name.to_string());
                Ok(v.clone())
            }
        }
    }

    /// An error naming the file's unused tensors, if any: a file for another graph (or another
    /// spec) must not half-load silently.
    pub fn check_all_used(&self) -> Result<(), DetectorError> {
        let unused = self.unused();
        match self {
            Weights::File { origin, .. } if !unused.is_empty() => Err(DetectorError::Weights {
                origin: origin.clone(),
                reason: format!(
                    "{} tensors are not parameters of this graph (first: {})",
                    unused.len(),
                    unused[..unused.len().min(5)].join(", ")
                ),
            }),
            _ => Ok(()),
        }
    }

    /// For a file: the tensors no layer asked for (a misnamed or stale file), sorted.
    pub fn unused(&self) -> Vec<String> {
        match self {
            Weights::Random(_) => Vec::new(),
            Weights::File { tensors, used, .. } => {
                let mut v: Vec<String> = tensors
                    .keys()
                    .filter(|k| !used.contains(*k))
                    .cloned()
                    .collect();
                v.sort();
                v
            }
        }
    }
}

/// Activation a builder convolution ends with.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BuildAct {
    None,
    Relu,
    /// YOLOv5's `x * sigmoid(x)`, as exporters emit it (Sigmoid + Mul).
    Silu,
    HardSwish,
    /// `relu6(x + 3) / 6`.
    HardSigmoid,
}

/// A graph under construction.
pub struct GraphBuilder<'w> {
    nodes: Vec<NodeProto>,
    inits: Vec<TensorProto>,
    shapes: HashMap<String, Vec<usize>>,
    weights: &'w mut Weights,
    /// Parameter count per name prefix (`backbone`, `neck`, ...): the text before the first dot.
    params: Vec<(String, usize)>,
    input: String,
}

fn attr_ints(name: &str, v: &[i64]) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        ints: v.to_vec(),
        r#type: Some(7),
        ..Default::default()
    }
}

fn attr_i(name: &str, v: i64) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        i: Some(v),
        r#type: Some(2),
        ..Default::default()
    }
}

fn attr_f(name: &str, v: f32) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        f: Some(v),
        r#type: Some(1),
        ..Default::default()
    }
}

fn attr_s(name: &str, v: &str) -> AttributeProto {
    AttributeProto {
        name: Some(name.into()),
        s: Some(v.as_bytes().to_vec()),
        r#type: Some(3),
        ..Default::default()
    }
}

fn value_info(name: &str, dims: &[usize]) -> ValueInfoProto {
    ValueInfoProto {
        name: Some(name.into()),
        r#type: Some(TypeProto {
            tensor_type: Some(TypeProtoTensor {
                elem_type: Some(data_type::FLOAT),
                shape: Some(TensorShapeProto {
                    dim: dims
                        .iter()
                        .map(|&d| Dimension {
                            dim_value: Some(d as i64),
                            dim_param: None,
                        })
                        .collect(),
                }),
            }),
        }),
    }
}

fn f32_tensor(name: &str, dims: &[usize], v: &[f32]) -> TensorProto {
    TensorProto {
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: Some(data_type::FLOAT),
        name: Some(name.into()),
        raw_data: Some(v.iter().flat_map(|x| x.to_le_bytes()).collect()),
        ..Default::default()
    }
}

fn i64_tensor(name: &str, v: &[i64]) -> TensorProto {
    TensorProto {
        dims: vec![v.len() as i64],
        data_type: Some(data_type::INT64),
        name: Some(name.into()),
        int64_data: v.to_vec(),
        ..Default::default()
    }
}

impl<'w> GraphBuilder<'w> {
    /// A graph with one NCHW float input `input` of `shape`.
    pub fn new(input: &str, shape: &[usize], weights: &'w mut Weights) -> Self {
        let mut shapes = HashMap::new();
        shapes.insert(input.to_string(), shape.to_vec());
        GraphBuilder {
            nodes: Vec::new(),
            inits: Vec::new(),
            shapes,
            weights,
            params: Vec::new(),
            input: input.to_string(),
        }
    }

    /// The shape of a value built so far.
    pub fn shape(&self, v: &str) -> &[usize] {
        self.shapes.get(v).map_or(&[], Vec::as_slice)
    }

    /// Channels of an NCHW value.
    pub fn channels(&self, v: &str) -> usize {
        self.shape(v).get(1).copied().unwrap_or(0)
    }

    /// Parameters per top-level name prefix, in first-use order.
    pub fn param_counts(&self) -> &[(String, usize)] {
        &self.params
    }

    fn count(&mut self, name: &str, n: usize) {
        let group = name.split('.').next().unwrap_or(name);
        match self.params.iter_mut().find(|(g, _)| g == group) {
            Some((_, c)) => *c += n,
            None => self.params.push((group.to_string(), n)),
        }
    }

    fn push(
        &mut self,
        name: &str,
        op: &str,
        inputs: &[&str],
        output: &str,
        shape: Vec<usize>,
        attrs: Vec<AttributeProto>,
    ) -> String {
        self.push_multi(name, op, inputs, &[(output, shape)], attrs);
        output.to_string()
    }

    fn push_multi(
        &mut self,
        name: &str,
        op: &str,
        inputs: &[&str],
        outputs: &[(&str, Vec<usize>)],
        attrs: Vec<AttributeProto>,
    ) {
        for (o, s) in outputs {
            self.shapes.insert(o.to_string(), s.clone());
        }
        self.nodes.push(NodeProto {
            input: inputs.iter().map(|s| s.to_string()).collect(),
            output: outputs.iter().map(|(o, _)| o.to_string()).collect(),
            name: Some(name.into()),
            op_type: Some(op.into()),
            attribute: attrs,
            domain: None,
        });
    }

    /// A constant the graph reads (not a parameter).
    pub fn constant(&mut self, name: &str, dims: &[usize], v: &[f32]) -> String {
        self.inits.push(f32_tensor(name, dims, v));
        self.shapes.insert(name.to_string(), dims.to_vec());
        name.to_string()
    }

    fn constant_i64(&mut self, name: &str, v: &[i64]) -> String {
        self.inits.push(i64_tensor(name, v));
        self.shapes.insert(name.to_string(), vec![v.len()]);
        name.to_string()
    }

    fn parameter(
        &mut self,
        name: &str,
        dims: &[usize],
        fan_in: usize,
        is_bias: bool,
    ) -> Result<String, DetectorError> {
        let v = self.weights.take(name, dims, fan_in, is_bias)?;
        self.count(name, v.len());
        self.inits.push(f32_tensor(name, dims, &v));
        Ok(name.to_string())
    }

    /// Convolution (BatchNorm folded: weight and bias) with "same" padding, `groups` groups,
    /// then `act`. Parameters are `{name}.weight` and `{name}.bias`; returns the output.
    #[allow(clippy::too_many_arguments)]
    pub fn conv(
        &mut self,
        name: &str,
        x: &str,
        cout: usize,
        k: usize,
        stride: usize,
        groups: usize,
        act: BuildAct,
    ) -> Result<String, DetectorError> {
        let s = self.shape(x).to_vec();
        let [n, cin, h, w] = s[..] else {
            return Err(DetectorError::Model(format!(
                "{name}: input `{x}` is not NCHW ({s:?})"
            )));
        };
        if groups == 0 || cin % groups != 0 || cout % groups != 0 {
            return Err(DetectorError::Model(format!(
                "{name}: {groups} groups do not divide {cin} -> {cout} channels"
            )));
        }
        let pad = k / 2;
        let (oh, ow) = (
            (h + 2 * pad - k) / stride + 1,
            (w + 2 * pad - k) / stride + 1,
        );
        let fan_in = cin / groups * k * k;
        let wname = self.parameter(
            &format!("{name}.weight"),
            &[cout, cin / groups, k, k],
            fan_in,
            false,
        )?;
        let bname = self.parameter(&format!("{name}.bias"), &[cout], fan_in, true)?;
        let pre = if act == BuildAct::None {
            name.to_string()
        } else {
            format!("{name}.conv")
        };
        let out_shape = vec![n, cout, oh, ow];
        let y = self.push(
            name,
            "Conv",
            &[x, &wname, &bname],
            &pre,
            out_shape,
            vec![
                attr_ints("kernel_shape", &[k as i64, k as i64]),
                attr_ints("strides", &[stride as i64, stride as i64]),
                attr_ints("pads", &[pad as i64; 4]),
                attr_i("group", groups as i64),
            ],
        );
        self.activation(name, &y, act)
    }

    /// `act(x)`, output named `name`; [`BuildAct::None`] returns `x`.
    pub fn activation(
        &mut self,
        name: &str,
        x: &str,
        act: BuildAct,
    ) -> Result<String, DetectorError> {
        let s = self.shape(x).to_vec();
        Ok(match act {
            BuildAct::None => x.to_string(),
            BuildAct::Relu => self.push(&format!("{name}.relu"), "Relu", &[x], name, s, vec![]),
            BuildAct::HardSwish => self.push(
                &format!("{name}.hardswish"),
                "HardSwish",
                &[x],
                name,
                s,
                vec![],
            ),
            BuildAct::HardSigmoid => self.push(
                &format!("{name}.hardsigmoid"),
                "HardSigmoid",
                &[x],
                name,
                s,
                vec![attr_f("alpha", 1.0 / 6.0), attr_f("beta", 0.5)],
            ),
            BuildAct::Silu => {
                let sig = format!("{name}.sigmoid");
                self.push(&sig, "Sigmoid", &[x], &sig, s.clone(), vec![]);
                self.push(&format!("{name}.mul"), "Mul", &[x, &sig], name, s, vec![])
            }
        })
    }

    /// Elementwise `a + b` / `a * b` (numpy broadcasting; the shape of the larger input).
    pub fn binary(&mut self, name: &str, op: &str, a: &str, b: &str) -> String {
        let (sa, sb) = (self.shape(a).to_vec(), self.shape(b).to_vec());
        let out = if sa.iter().product::<usize>() >= sb.iter().product::<usize>() {
            sa
        } else {
            sb
        };
        self.push(name, op, &[a, b], name, out, vec![])
    }

    /// `x op c` with a scalar constant.
    pub fn binary_scalar(&mut self, name: &str, op: &str, x: &str, c: f32) -> String {
        let k = self.constant(&format!("{name}.k"), &[1], &[c]);
        self.binary(name, op, x, &k)
    }

    pub fn global_avg_pool(&mut self, name: &str, x: &str) -> String {
        let mut s = self.shape(x).to_vec();
        s[2..].iter_mut().for_each(|d| *d = 1);
        self.push(name, "GlobalAveragePool", &[x], name, s, vec![])
    }

    pub fn max_pool(&mut self, name: &str, x: &str, k: usize) -> String {
        let s = self.shape(x).to_vec();
        let p = (k / 2) as i64;
        self.push(
            name,
            "MaxPool",
            &[x],
            name,
            s,
            vec![
                attr_ints("kernel_shape", &[k as i64, k as i64]),
                attr_ints("strides", &[1, 1]),
                attr_ints("pads", &[p, p, p, p]),
            ],
        )
    }

    pub fn concat(&mut self, name: &str, xs: &[&str], axis: usize) -> String {
        let mut s = self.shape(xs[0]).to_vec();
        s[axis] = xs.iter().map(|x| self.shape(x)[axis]).sum();
        self.push(
            name,
            "Concat",
            xs,
            name,
            s,
            vec![attr_i("axis", axis as i64)],
        )
    }

    /// Nearest-neighbour upsampling of the last two axes by `factor` (YOLOv5's nn.Upsample).
    pub fn upsample(&mut self, name: &str, x: &str, factor: usize) -> String {
        let mut s = self.shape(x).to_vec();
        let r = s.len();
        s[r - 2] *= factor;
        s[r - 1] *= factor;
        let sizes: Vec<i64> = s.iter().map(|&d| d as i64).collect();
        let sz = self.constant_i64(&format!("{name}.sizes"), &sizes);
        self.push(
            name,
            "Resize",
            &[x, "", "", &sz],
            name,
            s,
            vec![
                attr_s("mode", "nearest"),
                attr_s("coordinate_transformation_mode", "asymmetric"),
                attr_s("nearest_mode", "floor"),
            ],
        )
    }

    pub fn reshape(&mut self, name: &str, x: &str, shape: &[usize]) -> String {
        let t: Vec<i64> = shape.iter().map(|&d| d as i64).collect();
        let c = self.constant_i64(&format!("{name}.shape"), &t);
        self.push(name, "Reshape", &[x, &c], name, shape.to_vec(), vec![])
    }

    pub fn transpose(&mut self, name: &str, x: &str, perm: &[usize]) -> String {
        let s = self.shape(x).to_vec();
        let out = perm.iter().map(|&p| s[p]).collect();
        let p: Vec<i64> = perm.iter().map(|&p| p as i64).collect();
        self.push(
            name,
            "Transpose",
            &[x],
            name,
            out,
            vec![attr_ints("perm", &p)],
        )
    }

    pub fn sigmoid(&mut self, name: &str, x: &str) -> String {
        let s = self.shape(x).to_vec();
        self.push(name, "Sigmoid", &[x], name, s, vec![])
    }

    /// Splits `axis` into parts of `sizes`; outputs `{name}.0`, `{name}.1`, ...
    pub fn split(&mut self, name: &str, x: &str, axis: usize, sizes: &[usize]) -> Vec<String> {
        let s = self.shape(x).to_vec();
        let sp: Vec<i64> = sizes.iter().map(|&d| d as i64).collect();
        let c = self.constant_i64(&format!("{name}.split"), &sp);
        let outs: Vec<(String, Vec<usize>)> = sizes
            .iter()
            .enumerate()
            .map(|(i, &k)| {
                let mut o = s.clone();
                o[axis] = k;
                (format!("{name}.{i}"), o)
            })
            .collect();
        let refs: Vec<(&str, Vec<usize>)> =
            outs.iter().map(|(n, s)| (n.as_str(), s.clone())).collect();
        self.push_multi(
            name,
            "Split",
            &[x, &c],
            &refs,
            vec![attr_i("axis", axis as i64)],
        );
        outs.into_iter().map(|(n, _)| n).collect()
    }

    /// Flatten to `[n, rest]`.
    pub fn flatten(&mut self, name: &str, x: &str) -> String {
        let s = self.shape(x).to_vec();
        let out = vec![s[0], s[1..].iter().product()];
        self.push(name, "Flatten", &[x], name, out, vec![attr_i("axis", 1)])
    }

    /// Fully connected layer on `[n, k]` (`Gemm`, weight `[cout, k]` with transB = 1, as
    /// PyTorch's nn.Linear exports), then `act`.
    pub fn fully_connected(
        &mut self,
        name: &str,
        x: &str,
        cout: usize,
        act: BuildAct,
    ) -> Result<String, DetectorError> {
        let s = self.shape(x).to_vec();
        let [n, k] = s[..] else {
            return Err(DetectorError::Model(format!(
                "{name}: input `{x}` is not [n, k] ({s:?})"
            )));
        };
        let w = self.parameter(&format!("{name}.weight"), &[cout, k], k, false)?;
        let b = self.parameter(&format!("{name}.bias"), &[cout], k, true)?;
        let pre = if act == BuildAct::None {
            name.to_string()
        } else {
            format!("{name}.gemm")
        };
        let y = self.push(
            name,
            "Gemm",
            &[x, &w, &b],
            &pre,
            vec![n, cout],
            vec![attr_i("transB", 1)],
        );
        self.activation(name, &y, act)
    }

    /// The finished model with `outputs` as its graph outputs.
    pub fn finish(self, graph_name: &str, outputs: &[&str]) -> ModelProto {
        let input_shape = self.shapes[&self.input].clone();
        let output = outputs
            .iter()
            .map(|o| value_info(o, self.shapes.get(*o).map_or(&[][..], Vec::as_slice)))
            .collect();
        ModelProto {
            ir_version: Some(8),
            producer_name: Some("rpeod graph builder".into()),
            producer_version: Some(env!("CARGO_PKG_VERSION").into()),
            graph: Some(GraphProto {
                node: self.nodes,
                name: Some(graph_name.into()),
                initializer: self.inits,
                input: vec![value_info(&self.input, &input_shape)],
                output,
                value_info: vec![],
            }),
            opset_import: vec![OperatorSetIdProto {
                domain: Some(String::new()),
                version: Some(OPSET),
            }],
        }
    }
}
