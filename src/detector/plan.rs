//! Planning: an ONNX graph becomes a static list of kernel steps for one fixed input shape.
//!
//! Planning runs once per model and size, so it is written for clarity, not speed:
//! - every node whose inputs are all known (initializers, `Constant`, `Shape` of a value whose
//!   shape is fixed) is evaluated here, which folds the Shape/Gather/Slice/Cast/Floor/Unsqueeze/
//!   Concat chains exporters emit for Resize and Reshape targets into plain constants;
//! - every other node gets its output shapes inferred and becomes a [`Step`];
//! - Conv followed by its activation (Sigmoid + Mul = SiLU, Relu, Sigmoid) becomes one step;
//! - buffers are assigned by liveness so the engine allocates them once and reuses them.
//!
//! Errors name the node (`name (op_type)`) and say what is wrong with it.

use std::collections::HashMap;

use super::DetectorError;
use super::activation::Act;
use super::onnx::{ModelProto, NodeProto, data_type};
use super::tensor::{
    ConstTensor, broadcast_index, broadcast_shape, from_proto, norm_axis, strides,
};

/// Index of a runtime value in [`Plan::values`].
pub type ValueId = usize;

/// Operators the engine runs (after folding); listed in "unsupported operator" errors.
pub const RUNTIME_OPS: &str = "Conv, Gemm, MatMul (constant B), Relu, Sigmoid, HardSigmoid, \
     HardSwish, Add, Sub, Mul, Div, Pow, Concat, MaxPool, GlobalAveragePool, Resize (nearest), \
     Reshape, Flatten, Squeeze, Unsqueeze, Identity, Transpose, Split, Slice, Gather; plus, on constants, Constant, ConstantOfShape, Shape, Cast, Floor, Ceil, Sqrt, Neg";

/// Planning choices.
#[derive(Clone, Debug, Default)]
pub struct PlanOptions {
    /// Input height and width; `None` keeps the model's declared size.
    pub input_hw: Option<(usize, usize)>,
}

/// A tensor the engine holds at run time.
#[derive(Clone, Debug)]
pub struct Value {
    pub name: String,
    pub shape: Vec<usize>,
    /// Data of a constant that a runtime step reads (not a buffer).
    pub init: Option<Vec<f32>>,
}

impl Value {
    pub fn len(&self) -> usize {
        self.shape.iter().product()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

/// A convolution with its weights, geometry and fused activation.
#[derive(Clone, Debug)]
pub struct ConvParams {
    pub n: usize,
    pub cin: usize,
    pub h: usize,
    pub w: usize,
    pub cout: usize,
    pub oh: usize,
    pub ow: usize,
    pub kh: usize,
    pub kw: usize,
    pub sh: usize,
    pub sw: usize,
    /// Top and left padding (bottom/right are implied by `oh`, `ow`).
    pub ph: usize,
    pub pw: usize,
    pub dh: usize,
    pub dw: usize,
    pub group: usize,
    /// `[cout, cin / group, kh, kw]`, row-major.
    pub weight: Vec<f32>,
    /// `[cout]` (zeros without a bias input).
    pub bias: Vec<f32>,
    pub act: Act,
}

impl ConvParams {
    /// Rows of the im2col matrix of one group.
    pub fn k_per_group(&self) -> usize {
        self.cin / self.group * self.kh * self.kw
    }

    /// Whether the input can be used as the GEMM's right-hand side directly.
    pub fn is_pointwise(&self) -> bool {
        self.kh == 1
            && self.kw == 1
            && self.sh == 1
            && self.sw == 1
            && self.ph == 0
            && self.pw == 0
            && self.oh == self.h
            && self.ow == self.w
    }

    pub fn is_depthwise(&self) -> bool {
        self.group > 1 && self.group == self.cin && self.cout == self.cin
    }

    /// Output columns per tile: the im2col block (`cin * kh * kw` rows) stays near 512 KiB so
    /// it and the output tile live in L2 while the GEMM reads them.
    pub fn tile_cols(&self) -> usize {
        let k = (self.cin * self.kh * self.kw).max(1);
        let ohw = (self.oh * self.ow).max(1);
        (131_072 / k).clamp(256, 4096).min(ohw)
    }

    /// Scratch floats one thread's im2col tile needs (0 when not used).
    pub fn scratch_len(&self) -> usize {
        if self.is_pointwise() || self.is_depthwise() {
            0
        } else {
            self.cin * self.kh * self.kw * self.tile_cols()
        }
    }
}

/// Max pooling geometry (NCHW).
#[derive(Clone, Debug)]
pub struct PoolParams {
    pub kh: usize,
    pub kw: usize,
    pub sh: usize,
    pub sw: usize,
    pub ph: usize,
    pub pw: usize,
}

/// Elementwise binary operators.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum BinKind {
    Add,
    Sub,
    Mul,
    Div,
    Pow,
}

impl BinKind {
    pub fn apply(self, a: f32, b: f32) -> f32 {
        match self {
            BinKind::Add => a + b,
            BinKind::Sub => a - b,
            BinKind::Mul => a * b,
            BinKind::Div => a / b,
            BinKind::Pow => {
                if b == 2.0 {
                    a * a
                } else {
                    a.powf(b)
                }
            }
        }
    }
}

/// How the two inputs of a binary step line up with its output.
#[derive(Clone, Debug)]
pub enum Bcast {
    Same,
    /// The first input has one element.
    ScalarA,
    /// The second input has one element.
    ScalarB,
    /// The second input holds one value per run of `inner` consecutive outputs (the first input
    /// has the output's shape): a `[n, c, 1, 1]` channel gate on `[n, c, h, w]`, as
    /// squeeze-and-excitation multiplies, without an index per element.
    RepeatB(usize),
    /// As `RepeatB` with the roles of the inputs swapped.
    RepeatA(usize),
    /// General numpy broadcasting: source index of each output element, per input.
    Index(Vec<u32>, Vec<u32>),
}

/// What a step computes.
#[derive(Clone, Debug)]
pub enum Op {
    Conv(Box<ConvParams>),
    Act(Act),
    Binary {
        kind: BinKind,
        bcast: Bcast,
    },
    MaxPool(PoolParams),
    /// Mean over everything after the first two axes (`[n, c, ...] -> [n, c, 1, ...]`).
    GlobalAvgPool,
    /// Nearest-neighbour resize of the last two axes: source row of each output row, source
    /// column of each output column.
    ResizeNearest {
        rows: Vec<u32>,
        cols: Vec<u32>,
    },
    Concat {
        axis: usize,
    },
    Split {
        axis: usize,
    },
    /// `batched`: the same permutation seen as `[b, r, c] -> [b, c, r]` when it is one (the
    /// Detect head's `(0, 1, 3, 4, 2)` is), run as a cache-blocked 2-D transpose.
    Transpose {
        perm: Vec<usize>,
        batched: Option<(usize, usize, usize)>,
    },
    /// Output element `i` = input element `index[i]` (Slice, Gather).
    Gather {
        index: Vec<u32>,
    },
    /// Same elements, new shape (Reshape, Flatten, Squeeze, Unsqueeze, Identity).
    Copy,
}

impl Op {
    pub fn kind(&self) -> String {
        match self {
            Op::Conv(c) if c.act != Act::None => format!("Conv+{}", c.act.name()),
            Op::Conv(_) => "Conv".into(),
            Op::Act(a) => a.name().into(),
            Op::Binary { kind, .. } => format!("{kind:?}"),
            Op::MaxPool(_) => "MaxPool".into(),
            Op::GlobalAvgPool => "GlobalAveragePool".into(),
            Op::ResizeNearest { .. } => "Resize".into(),
            Op::Concat { .. } => "Concat".into(),
            Op::Split { .. } => "Split".into(),
            Op::Transpose { .. } => "Transpose".into(),
            Op::Gather { .. } => "Gather".into(),
            Op::Copy => "Copy".into(),
        }
    }
}

/// One kernel call.
#[derive(Clone, Debug)]
pub struct Step {
    /// The ONNX node's name (the first node of a fused group).
    pub name: String,
    pub op: Op,
    pub inputs: Vec<ValueId>,
    pub outputs: Vec<ValueId>,
}

/// Where a value's data lives while the engine runs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Slot {
    /// Plan-time constant (`Value::init`).
    Const,
    /// Engine buffer `i`, shared with values whose lifetimes do not overlap.
    Buf(usize),
    /// Never read (a value a fusion made dead).
    Unused,
}

/// Counts for `model-info`.
#[derive(Clone, Debug, Default)]
pub struct PlanStats {
    pub onnx_nodes: usize,
    pub folded_nodes: usize,
    pub fused_activations: usize,
    pub parameters: usize,
    pub opset: i64,
    pub producer: String,
}

/// A model planned for one input shape.
#[derive(Clone, Debug)]
pub struct Plan {
    pub values: Vec<Value>,
    pub steps: Vec<Step>,
    pub input: ValueId,
    pub input_name: String,
    /// Graph outputs, in model order.
    pub outputs: Vec<(String, ValueId)>,
    pub slots: Vec<Slot>,
    /// Length of every engine buffer.
    pub buffer_lens: Vec<usize>,
    /// Length of one thread's im2col scratch buffer.
    pub scratch_len: usize,
    pub stats: PlanStats,
}

/// A value during planning: known data, or a runtime tensor.
#[derive(Clone, Debug)]
enum Val {
    Const(ConstTensor),
    Rt(ValueId),
}

struct Planner {
    values: Vec<Value>,
    steps: Vec<Step>,
    env: HashMap<String, Val>,
    folded: usize,
}

fn node_err(node: &NodeProto, reason: impl Into<String>) -> DetectorError {
    DetectorError::Node {
        node: node.label(),
        reason: reason.into(),
    }
}

fn to_usize(v: &[i64], node: &NodeProto, what: &str) -> Result<Vec<usize>, DetectorError> {
    v.iter()
        .map(|&x| {
            usize::try_from(x)
                .map_err(|_| node_err(node, format!("{what} has a negative value {x}")))
        })
        .collect()
}

impl Plan {
    /// Plans `model` for the input size in `opts`.
    pub fn new(model: &ModelProto, opts: &PlanOptions) -> Result<Plan, DetectorError> {
        let graph = model
            .graph
            .as_ref()
            .ok_or_else(|| DetectorError::Model("no graph".into()))?;
        let opset = model
            .opset_import
            .iter()
            .filter(|o| o.domain.as_deref().unwrap_or("").is_empty())
            .filter_map(|o| o.version)
            .next()
            .unwrap_or(1);
        let mut p = Planner {
            values: Vec::new(),
            steps: Vec::new(),
            env: HashMap::new(),
            folded: 0,
        };
        let mut parameters = 0;
        for t in &graph.initializer {
            let name = t.name.clone().unwrap_or_default();
            let c = from_proto(t, &name)?;
            if c.is_float() {
                parameters += c.len();
            }
            p.env.insert(name, Val::Const(c));
        }
        // The one runtime input: the graph input that is not an initializer.
        let inputs: Vec<_> = graph
            .input
            .iter()
            .filter(|i| !p.env.contains_key(i.name.as_deref().unwrap_or("")))
            .collect();
        let [input] = inputs.as_slice() else {
            return Err(DetectorError::Model(format!(
                "expected exactly one (image) input, found {}",
                inputs.len()
            )));
        };
        let input_name = input.name.clone().unwrap_or_default();
        let elem = input
            .r#type
            .as_ref()
            .and_then(|t| t.tensor_type.as_ref())
            .and_then(|t| t.elem_type);
        if elem.is_some_and(|e| e != data_type::FLOAT) {
            return Err(DetectorError::Model(format!(
                "input `{input_name}` is not float32 (ONNX type {})",
                elem.unwrap_or(0)
            )));
        }
        let dims = input.dims().ok_or_else(|| {
            DetectorError::Model(format!("input `{input_name}` declares no shape"))
        })?;
        let mut shape: Vec<usize> = dims
            .iter()
            .enumerate()
            .map(|(i, d)| match d {
                Some(v) if *v > 0 => Ok(*v as usize),
                _ if i == 0 => Ok(1),
                _ => Err(DetectorError::Model(format!(
                    "input `{input_name}` dimension {i} is symbolic; give the input size"
                ))),
            })
            .collect::<Result<_, _>>()
            .or_else(|e| match (opts.input_hw, dims.len()) {
                (Some(_), 4) => Ok(vec![1, dims[1].unwrap_or(3).max(1) as usize, 0, 0]),
                _ => Err(e),
            })?;
        if let Some((h, w)) = opts.input_hw {
            if shape.len() != 4 {
                return Err(DetectorError::Model(format!(
                    "input `{input_name}` is not NCHW ({shape:?}); cannot set its size"
                )));
            }
            if h == 0 || w == 0 {
                return Err(DetectorError::Model("input size must be positive".into()));
            }
            shape[2] = h;
            shape[3] = w;
        }
        let input_id = p.new_value(&input_name, shape, None);
        p.env.insert(input_name.clone(), Val::Rt(input_id));

        for node in &graph.node {
            p.node(node, opset)?;
        }
        let mut outputs = Vec::new();
        for o in &graph.output {
            let name = o.name.clone().unwrap_or_default();
            match p.env.get(&name) {
                Some(Val::Rt(id)) => outputs.push((name, *id)),
                Some(Val::Const(_)) => {
                    return Err(DetectorError::Model(format!(
                        "output `{name}` is a constant; nothing to run"
                    )));
                }
                None => {
                    return Err(DetectorError::Model(format!(
                        "output `{name}` is produced by no node"
                    )));
                }
            }
        }
        if outputs.is_empty() {
            return Err(DetectorError::Model("the graph declares no outputs".into()));
        }
        let mut steps = p.steps;
        let keep: Vec<ValueId> = outputs.iter().map(|o| o.1).collect();
        let fused = fuse_activations(&mut steps, &keep);
        let (slots, buffer_lens) = assign_buffers(&p.values, &steps, input_id, &keep);
        let scratch_len = steps
            .iter()
            .filter_map(|s| match &s.op {
                Op::Conv(c) => Some(c.scratch_len()),
                _ => None,
            })
            .max()
            .unwrap_or(0);
        Ok(Plan {
            values: p.values,
            steps,
            input: input_id,
            input_name,
            outputs,
            slots,
            buffer_lens,
            scratch_len,
            stats: PlanStats {
                onnx_nodes: graph.node.len(),
                folded_nodes: p.folded,
                fused_activations: fused,
                parameters,
                opset,
                producer: model.producer_name.clone().unwrap_or_default(),
            },
        })
    }

    pub fn input_shape(&self) -> &[usize] {
        &self.values[self.input].shape
    }

    /// Floats held by engine buffers (activations), for `model-info`.
    pub fn activation_floats(&self) -> usize {
        self.buffer_lens.iter().sum::<usize>() + self.scratch_len
    }
}

impl Planner {
    fn new_value(&mut self, name: &str, shape: Vec<usize>, init: Option<Vec<f32>>) -> ValueId {
        self.values.push(Value {
            name: name.to_string(),
            shape,
            init,
        });
        self.values.len() - 1
    }

    /// Input `i` of `node`, `None` when absent or given as "".
    fn input(&self, node: &NodeProto, i: usize) -> Result<Option<Val>, DetectorError> {
        match node.input.get(i).map(String::as_str) {
            None | Some("") => Ok(None),
            Some(name) => {
                self.env.get(name).cloned().map(Some).ok_or_else(|| {
                    node_err(node, format!("input `{name}` is not defined before it"))
                })
            }
        }
    }

    fn req_input(&self, node: &NodeProto, i: usize) -> Result<Val, DetectorError> {
        self.input(node, i)?
            .ok_or_else(|| node_err(node, format!("missing input {i}")))
    }

    fn const_input(
        &self,
        node: &NodeProto,
        i: usize,
    ) -> Result<Option<ConstTensor>, DetectorError> {
        match self.input(node, i)? {
            None => Ok(None),
            Some(Val::Const(c)) => Ok(Some(c)),
            Some(Val::Rt(_)) => Err(node_err(
                node,
                format!("input {i} must be a constant (it is computed at run time)"),
            )),
        }
    }

    fn shape_of(&self, v: &Val) -> Vec<usize> {
        match v {
            Val::Const(c) => c.shape.clone(),
            Val::Rt(id) => self.values[*id].shape.clone(),
        }
    }

    /// A runtime value for `v`, materialising a constant when a step reads it.
    fn rt(&mut self, v: &Val, name: &str) -> ValueId {
        match v {
            Val::Rt(id) => *id,
            Val::Const(c) => self.new_value(name, c.shape.clone(), Some(c.to_f32())),
        }
    }

    fn output_name(node: &NodeProto, i: usize) -> Result<&str, DetectorError> {
        node.output
            .get(i)
            .map(String::as_str)
            .ok_or_else(|| node_err(node, format!("missing output {i}")))
    }

    fn set_const(&mut self, node: &NodeProto, c: ConstTensor) -> Result<(), DetectorError> {
        let name = Self::output_name(node, 0)?.to_string();
        self.env.insert(name, Val::Const(c));
        self.folded += 1;
        Ok(())
    }

    fn push_step(
        &mut self,
        node: &NodeProto,
        op: Op,
        inputs: Vec<ValueId>,
        out_shapes: Vec<Vec<usize>>,
    ) -> Result<(), DetectorError> {
        let mut outputs = Vec::new();
        for (i, s) in out_shapes.into_iter().enumerate() {
            let name = Self::output_name(node, i)?.to_string();
            let id = self.new_value(&name, s, None);
            self.env.insert(name, Val::Rt(id));
            outputs.push(id);
        }
        self.steps.push(Step {
            name: node.name.clone().unwrap_or_default(),
            op,
            inputs,
            outputs,
        });
        Ok(())
    }

    fn node(&mut self, node: &NodeProto, opset: i64) -> Result<(), DetectorError> {
        let op = node.op_type.as_deref().unwrap_or("");
        if !node.domain.as_deref().unwrap_or("").is_empty() {
            return Err(DetectorError::UnsupportedOp {
                node: format!(
                    "{} in domain `{}`",
                    node.label(),
                    node.domain.as_deref().unwrap_or("")
                ),
                supported: RUNTIME_OPS.into(),
            });
        }
        if op == "Constant" {
            let a = node
                .attr("value")
                .and_then(|a| a.t.as_ref())
                .ok_or_else(|| node_err(node, "only the `value` tensor form is supported"))?;
            let c = from_proto(a, Self::output_name(node, 0)?)?;
            return self.set_const(node, c);
        }
        if op == "Shape" {
            let x = self.req_input(node, 0)?;
            let s = self.shape_of(&x);
            let v: Vec<i64> = s.iter().map(|&d| d as i64).collect();
            return self.set_const(node, ConstTensor::i64(vec![v.len()], v));
        }
        let ins: Vec<Option<Val>> = (0..node.input.len())
            .map(|i| self.input(node, i))
            .collect::<Result<_, _>>()?;
        let all_const = ins.iter().all(|v| !matches!(v, Some(Val::Rt(_))));
        // Weight-carrying ops never fold; everything else folds when its inputs are known.
        if all_const && !ins.is_empty() && !matches!(op, "Conv" | "MaxPool" | "Resize") {
            let consts: Vec<Option<ConstTensor>> = ins
                .into_iter()
                .map(|v| match v {
                    Some(Val::Const(c)) => Some(c),
                    _ => None,
                })
                .collect();
            let outs = fold(node, op, &consts, opset)?;
            for (i, c) in outs.into_iter().enumerate() {
                let name = Self::output_name(node, i)?.to_string();
                self.env.insert(name, Val::Const(c));
            }
            self.folded += 1;
            return Ok(());
        }
        match op {
            "Conv" => self.conv(node),
            "Relu" | "Sigmoid" | "HardSwish" | "HardSigmoid" => {
                let x = self.req_input(node, 0)?;
                let s = self.shape_of(&x);
                let id = self.rt(&x, &node.input[0]);
                let act = match op {
                    "Relu" => Act::Relu,
                    "Sigmoid" => Act::Sigmoid,
                    "HardSwish" => Act::HardSwish,
                    _ => Act::HardSigmoid {
                        alpha: node.attr_f("alpha").unwrap_or(0.2),
                        beta: node.attr_f("beta").unwrap_or(0.5),
                    },
                };
                self.push_step(node, Op::Act(act), vec![id], vec![s])
            }
            "Gemm" | "MatMul" => self.fully_connected(node, op),
            "GlobalAveragePool" => {
                let x = self.req_input(node, 0)?;
                let s = self.shape_of(&x);
                if s.len() < 3 {
                    return Err(node_err(node, format!("input {s:?} has no spatial axes")));
                }
                let mut out = s.clone();
                out[2..].iter_mut().for_each(|d| *d = 1);
                let id = self.rt(&x, &node.input[0]);
                self.push_step(node, Op::GlobalAvgPool, vec![id], vec![out])
            }
            "Add" | "Sub" | "Mul" | "Div" | "Pow" => self.binary(node, op),
            "MaxPool" => self.maxpool(node),
            "Resize" | "Upsample" => self.resize(node, opset),
            "Concat" => {
                let mut vals = Vec::new();
                for i in 0..node.input.len() {
                    vals.push(self.req_input(node, i)?);
                }
                let shapes: Vec<Vec<usize>> = vals.iter().map(|v| self.shape_of(v)).collect();
                let (axis, out) = concat_shape(node, &shapes)?;
                // Empty inputs contribute nothing and are dropped.
                let mut ids = Vec::new();
                for (v, s) in vals.iter().zip(&shapes) {
                    if s.iter().product::<usize>() > 0 {
                        ids.push(self.rt(v, &node.name.clone().unwrap_or_default()));
                    }
                }
                self.push_step(node, Op::Concat { axis }, ids, vec![out])
            }
            "Split" => {
                let x = self.req_input(node, 0)?;
                let s = self.shape_of(&x);
                let split = self.const_input(node, 1)?.map(|c| c.to_i64());
                let outs = split_shapes(node, &s, split, opset)?;
                let axis = split_axis(node, &s)?;
                let id = self.rt(&x, &node.input[0]);
                self.push_step(node, Op::Split { axis }, vec![id], outs)
            }
            "Transpose" => {
                let x = self.req_input(node, 0)?;
                let s = self.shape_of(&x);
                let perm = transpose_perm(node, s.len())?;
                if s.len() > super::kernels::MAX_RANK {
                    return Err(node_err(
                        node,
                        format!("rank {} is above {}", s.len(), super::kernels::MAX_RANK),
                    ));
                }
                let out = perm.iter().map(|&p| s[p]).collect();
                let batched = as_batched_2d(&s, &perm);
                let id = self.rt(&x, &node.input[0]);
                self.push_step(node, Op::Transpose { perm, batched }, vec![id], vec![out])
            }
            "Reshape" | "Flatten" | "Squeeze" | "Unsqueeze" | "Identity" => {
                let x = self.req_input(node, 0)?;
                let s = self.shape_of(&x);
                let arg = self.const_input(node, 1)?;
                let out = reshape_like(node, op, &s, arg.as_ref(), opset)?;
                let id = self.rt(&x, &node.input[0]);
                self.push_step(node, Op::Copy, vec![id], vec![out])
            }
            "Slice" | "Gather" => {
                let x = self.req_input(node, 0)?;
                let s = self.shape_of(&x);
                let n: usize = s.iter().product();
                let probe = ConstTensor::i64(s.clone(), (0..n as i64).collect());
                let mut consts = vec![Some(probe)];
                for i in 1..node.input.len() {
                    consts.push(self.const_input(node, i)?);
                }
                let out = fold(node, op, &consts, opset)?.remove(0);
                let index = out.to_i64().into_iter().map(|i| i as u32).collect();
                let id = self.rt(&x, &node.input[0]);
                self.push_step(node, Op::Gather { index }, vec![id], vec![out.shape])
            }
            _ => Err(DetectorError::UnsupportedOp {
                node: node.label(),
                supported: RUNTIME_OPS.into(),
            }),
        }
    }

    fn conv(&mut self, node: &NodeProto) -> Result<(), DetectorError> {
        let x = self.req_input(node, 0)?;
        let s = self.shape_of(&x);
        let w = self
            .const_input(node, 1)?
            .ok_or_else(|| node_err(node, "missing weights"))?;
        let [n, cin, h, wd] = s[..] else {
            return Err(node_err(node, format!("input is not NCHW: {s:?}")));
        };
        let [cout, cin_g, kh, kw] = w.shape[..] else {
            return Err(node_err(
                node,
                format!("weights are not 4-D: {:?}", w.shape),
            ));
        };
        if cout == 0 || kh == 0 || kw == 0 {
            return Err(node_err(node, format!("empty weights {:?}", w.shape)));
        }
        let group = node.attr_i("group").unwrap_or(1);
        let group = usize::try_from(group)
            .ok()
            .filter(|&g| g > 0 && cin % g == 0 && cout % g == 0 && cin / g == cin_g)
            .ok_or_else(|| {
                node_err(
                    node,
                    format!(
                        "group {group} does not fit input channels {cin} and weights {:?}",
                        w.shape
                    ),
                )
            })?;
        let bias = match self.const_input(node, 2)? {
            Some(b) if b.len() == cout => b.to_f32(),
            Some(b) => {
                return Err(node_err(
                    node,
                    format!("bias has {} values for {cout} outputs", b.len()),
                ));
            }
            None => vec![0.0; cout],
        };
        if let Some(ks) = node.attr_ints("kernel_shape")
            && ks != [kh as i64, kw as i64]
        {
            return Err(node_err(
                node,
                format!("kernel_shape {ks:?} disagrees with weights"),
            ));
        }
        let two = |name: &str| -> Result<[usize; 2], DetectorError> {
            match node.attr_ints(name) {
                None => Ok([1, 1]),
                Some(v) => match to_usize(v, node, name)?[..] {
                    [a, b] if a > 0 && b > 0 => Ok([a, b]),
                    _ => Err(node_err(
                        node,
                        format!("{name} must be two positive values, got {v:?}"),
                    )),
                },
            }
        };
        let [sh, sw] = two("strides")?;
        let [dh, dw] = two("dilations")?;
        let pads = conv_pads(node, [h, wd], [kh, kw], [sh, sw], [dh, dw])?;
        let out = |len: usize, k: usize, s: usize, d: usize, p0: usize, p1: usize| {
            let eff = d * (k - 1) + 1;
            (len + p0 + p1).checked_sub(eff).map(|v| v / s + 1)
        };
        let (Some(oh), Some(ow)) = (
            out(h, kh, sh, dh, pads[0], pads[2]),
            out(wd, kw, sw, dw, pads[1], pads[3]),
        ) else {
            return Err(node_err(
                node,
                format!("kernel larger than the padded input {s:?}"),
            ));
        };
        let params = ConvParams {
            n,
            cin,
            h,
            w: wd,
            cout,
            oh,
            ow,
            kh,
            kw,
            sh,
            sw,
            ph: pads[0],
            pw: pads[1],
            dh,
            dw,
            group,
            weight: w.to_f32(),
            bias,
            act: Act::None,
        };
        let id = self.rt(&x, &node.input[0]);
        self.push_step(
            node,
            Op::Conv(Box::new(params)),
            vec![id],
            vec![vec![n, cout, oh, ow]],
        )
    }

    fn binary(&mut self, node: &NodeProto, op: &str) -> Result<(), DetectorError> {
        let a = self.req_input(node, 0)?;
        let b = self.req_input(node, 1)?;
        let (sa, sb) = (self.shape_of(&a), self.shape_of(&b));
        let out = broadcast_shape(&sa, &sb)
            .ok_or_else(|| node_err(node, format!("shapes {sa:?} and {sb:?} do not broadcast")))?;
        let kind = match op {
            "Add" => BinKind::Add,
            "Sub" => BinKind::Sub,
            "Mul" => BinKind::Mul,
            "Div" => BinKind::Div,
            _ => BinKind::Pow,
        };
        let (na, nb): (usize, usize) = (sa.iter().product(), sb.iter().product());
        let bcast = if sa == sb {
            Bcast::Same
        } else if na == 1 {
            Bcast::ScalarA
        } else if nb == 1 {
            Bcast::ScalarB
        } else if let Some(inner) = (sa == out).then(|| repeat_run(&sb, &out)).flatten() {
            Bcast::RepeatB(inner)
        } else if let Some(inner) = (sb == out).then(|| repeat_run(&sa, &out)).flatten() {
            Bcast::RepeatA(inner)
        } else {
            let ia = broadcast_index(&sa, &out)
                .into_iter()
                .map(|i| i as u32)
                .collect();
            let ib = broadcast_index(&sb, &out)
                .into_iter()
                .map(|i| i as u32)
                .collect();
            Bcast::Index(ia, ib)
        };
        let ida = self.rt(&a, &node.input[0]);
        let idb = self.rt(&b, &node.input[1]);
        self.push_step(node, Op::Binary { kind, bcast }, vec![ida, idb], vec![out])
    }

    /// `Gemm` (`Y = alpha * A B + beta * C`, B constant) and `MatMul` with a constant 2-D `B`,
    /// planned as a 1x1 convolution of `rows` 1x1 maps so they share the convolution's GEMM,
    /// bias and fused activation. `C` must broadcast as a per-column bias.
    fn fully_connected(&mut self, node: &NodeProto, op: &str) -> Result<(), DetectorError> {
        let a = self.req_input(node, 0)?;
        let sa = self.shape_of(&a);
        let b = self
            .const_input(node, 1)?
            .ok_or_else(|| node_err(node, "missing B"))?;
        let [kb0, kb1] = b.shape[..] else {
            return Err(node_err(
                node,
                format!("B must be a 2-D constant, got {:?}", b.shape),
            ));
        };
        let gemm = op == "Gemm";
        if gemm && sa.len() != 2 {
            return Err(node_err(node, format!("A must be 2-D, got {sa:?}")));
        }
        if gemm && node.attr_i("transA").unwrap_or(0) != 0 {
            return Err(node_err(node, "transA=1 is not supported"));
        }
        let Some((&k, lead)) = sa.split_last() else {
            return Err(node_err(node, "A is a scalar"));
        };
        let trans_b = gemm && node.attr_i("transB").unwrap_or(0) != 0;
        let (bk, cout) = if trans_b { (kb1, kb0) } else { (kb0, kb1) };
        if bk != k || k == 0 || cout == 0 {
            return Err(node_err(
                node,
                format!("A {sa:?} and B {:?} do not multiply", b.shape),
            ));
        }
        let alpha = if gemm {
            node.attr_f("alpha").unwrap_or(1.0)
        } else {
            1.0
        };
        let bv = b.to_f32();
        // The convolution wants `[cout, k]` rows.
        let weight: Vec<f32> = if trans_b {
            bv.iter().map(|&v| alpha * v).collect()
        } else {
            (0..cout * k)
                .map(|i| alpha * bv[(i % k) * cout + i / k])
                .collect()
        };
        let bias = match self.const_input(node, 2)? {
            Some(c) if gemm => {
                let beta = node.attr_f("beta").unwrap_or(1.0);
                let v = c.to_f32();
                let rows_one = c.shape.len() < 2 || c.shape[0] == 1;
                match v.len() {
                    1 => vec![beta * v[0]; cout],
                    n if n == cout && rows_one => v.iter().map(|&x| beta * x).collect(),
                    _ => {
                        return Err(node_err(
                            node,
                            format!("C {:?} is not a per-column bias of {cout}", c.shape),
                        ));
                    }
                }
            }
            _ => vec![0.0; cout],
        };
        let rows: usize = lead.iter().product();
        let params = ConvParams {
            n: rows,
            cin: k,
            h: 1,
            w: 1,
            cout,
            oh: 1,
            ow: 1,
            kh: 1,
            kw: 1,
            sh: 1,
            sw: 1,
            ph: 0,
            pw: 0,
            dh: 1,
            dw: 1,
            group: 1,
            weight,
            bias,
            act: Act::None,
        };
        let mut out = lead.to_vec();
        out.push(cout);
        let id = self.rt(&a, &node.input[0]);
        self.push_step(node, Op::Conv(Box::new(params)), vec![id], vec![out])
    }

    fn maxpool(&mut self, node: &NodeProto) -> Result<(), DetectorError> {
        let x = self.req_input(node, 0)?;
        let s = self.shape_of(&x);
        let [n, c, h, w] = s[..] else {
            return Err(node_err(node, format!("input is not NCHW: {s:?}")));
        };
        if w > super::kernels::MAX_POOL_WIDTH {
            return Err(node_err(
                node,
                format!(
                    "input width {w} is above {}",
                    super::kernels::MAX_POOL_WIDTH
                ),
            ));
        }
        let k = node
            .attr_ints("kernel_shape")
            .ok_or_else(|| node_err(node, "kernel_shape is required"))?;
        let [kh, kw] = to_usize(k, node, "kernel_shape")?[..] else {
            return Err(node_err(node, "only 2-D pooling is supported"));
        };
        let strides = match node.attr_ints("strides") {
            Some(v) => to_usize(v, node, "strides")?,
            None => vec![1, 1],
        };
        if node
            .attr_ints("dilations")
            .is_some_and(|d| d.iter().any(|&v| v != 1))
        {
            return Err(node_err(node, "dilated pooling is not supported"));
        }
        if node.attr_i("ceil_mode").unwrap_or(0) != 0 {
            return Err(node_err(node, "ceil_mode=1 is not supported"));
        }
        let [sh, sw] = strides[..] else {
            return Err(node_err(node, "strides must have two values"));
        };
        if kh == 0 || kw == 0 || sh == 0 || sw == 0 {
            return Err(node_err(node, "kernel and strides must be positive"));
        }
        let pads = conv_pads(node, [h, w], [kh, kw], [sh, sw], [1, 1])?;
        let oh = (h + pads[0] + pads[2]).checked_sub(kh).map(|v| v / sh + 1);
        let ow = (w + pads[1] + pads[3]).checked_sub(kw).map(|v| v / sw + 1);
        let (Some(oh), Some(ow)) = (oh, ow) else {
            return Err(node_err(node, "kernel larger than the padded input"));
        };
        let p = PoolParams {
            kh,
            kw,
            sh,
            sw,
            ph: pads[0],
            pw: pads[1],
        };
        let id = self.rt(&x, &node.input[0]);
        self.push_step(node, Op::MaxPool(p), vec![id], vec![vec![n, c, oh, ow]])
    }

    fn resize(&mut self, node: &NodeProto, opset: i64) -> Result<(), DetectorError> {
        let x = self.req_input(node, 0)?;
        let s = self.shape_of(&x);
        let mode = node.attr_s("mode").unwrap_or_else(|| "nearest".into());
        if mode != "nearest" {
            return Err(node_err(
                node,
                format!("mode `{mode}` is not supported (only nearest)"),
            ));
        }
        // Opset 10 (and Upsample) take (X, scales); 11+ take (X, roi, scales, sizes).
        let (scales, sizes) = if opset < 11 || node.op_type.as_deref() == Some("Upsample") {
            (self.const_input(node, 1)?, None)
        } else {
            (self.const_input(node, 2)?, self.const_input(node, 3)?)
        };
        let rank = s.len();
        let (out, scale): (Vec<usize>, Vec<f64>) = match (sizes, scales) {
            (Some(sz), _) if !sz.is_empty() => {
                let o = to_usize(&sz.to_i64(), node, "sizes")?;
                let sc = o
                    .iter()
                    .zip(&s)
                    .map(|(&o, &i)| o as f64 / i.max(1) as f64)
                    .collect();
                (o, sc)
            }
            (_, Some(sc)) if !sc.is_empty() => {
                let sc = sc.to_f64();
                let o = s
                    .iter()
                    .zip(&sc)
                    .map(|(&i, &f)| (i as f64 * f).floor() as usize)
                    .collect();
                (o, sc)
            }
            _ => return Err(node_err(node, "needs constant scales or sizes")),
        };
        if out.len() != rank || rank < 2 || out[..rank - 2] != s[..rank - 2] {
            return Err(node_err(
                node,
                format!("only the last two axes may be resized ({s:?} -> {out:?})"),
            ));
        }
        let ctm = node
            .attr_s("coordinate_transformation_mode")
            .unwrap_or_else(|| {
                if opset < 11 {
                    "asymmetric".into()
                } else {
                    "half_pixel".into()
                }
            });
        let nearest = node
            .attr_s("nearest_mode")
            .unwrap_or_else(|| "round_prefer_floor".into());
        let map = |axis: usize| -> Result<Vec<u32>, DetectorError> {
            let (inn, o, sc) = (s[axis], out[axis], scale[axis]);
            (0..o)
                .map(|i| {
                    let x = match ctm.as_str() {
                        "asymmetric" => i as f64 / sc,
                        "half_pixel" => (i as f64 + 0.5) / sc - 0.5,
                        "pytorch_half_pixel" if o > 1 => (i as f64 + 0.5) / sc - 0.5,
                        "pytorch_half_pixel" => 0.0,
                        "align_corners" if o > 1 => {
                            i as f64 * (inn as f64 - 1.0) / (o as f64 - 1.0)
                        }
                        "align_corners" => 0.0,
                        other => {
                            return Err(node_err(
                                node,
                                format!(
                                    "coordinate_transformation_mode `{other}` is not supported"
                                ),
                            ));
                        }
                    };
                    let r = match nearest.as_str() {
                        "floor" => x.floor(),
                        "ceil" => x.ceil(),
                        "round_prefer_ceil" => (x + 0.5).floor(),
                        "round_prefer_floor" => (x - 0.5).ceil(),
                        other => {
                            return Err(node_err(
                                node,
                                format!("nearest_mode `{other}` is not supported"),
                            ));
                        }
                    };
                    Ok(r.clamp(0.0, inn as f64 - 1.0) as u32)
                })
                .collect()
        };
        let rows = map(rank - 2)?;
        let cols = map(rank - 1)?;
        let id = self.rt(&x, &node.input[0]);
        self.push_step(node, Op::ResizeNearest { rows, cols }, vec![id], vec![out])
    }
}

/// `Some(inner)` when `small`, right-aligned to `out`, equals `out` on its leading axes and is 1
/// on the rest: each of its values then covers `inner` consecutive output elements.
fn repeat_run(small: &[usize], out: &[usize]) -> Option<usize> {
    if small.len() > out.len() {
        return None;
    }
    let pad = out.len() - small.len();
    let full = |d: usize| if d < pad { 1 } else { small[d - pad] };
    // Leading axes: the small tensor must match (unit leading axes of `out` also match).
    let split = (0..=out.len())
        .rev()
        .find(|&d| (0..d).all(|i| full(i) == out[i]))?;
    if (split..out.len()).any(|i| full(i) != 1) {
        return None;
    }
    let inner: usize = out[split..].iter().product();
    (inner > 1).then_some(inner)
}

/// `[top, left, bottom, right]` padding from `pads` or `auto_pad`.
fn conv_pads(
    node: &NodeProto,
    hw: [usize; 2],
    k: [usize; 2],
    s: [usize; 2],
    d: [usize; 2],
) -> Result<[usize; 4], DetectorError> {
    let auto = node.attr_s("auto_pad").unwrap_or_else(|| "NOTSET".into());
    match auto.as_str() {
        "NOTSET" => match node.attr_ints("pads") {
            None => Ok([0; 4]),
            Some(p) => match to_usize(p, node, "pads")?[..] {
                [a, b, c, e] => Ok([a, b, c, e]),
                _ => Err(node_err(
                    node,
                    format!("pads must have 4 values, got {p:?}"),
                )),
            },
        },
        "VALID" => Ok([0; 4]),
        "SAME_UPPER" | "SAME_LOWER" => {
            let mut out = [0; 4];
            for i in 0..2 {
                let o = hw[i].div_ceil(s[i]);
                let need = ((o - 1) * s[i] + d[i] * (k[i] - 1) + 1).saturating_sub(hw[i]);
                let (lo, hi) = if auto == "SAME_UPPER" {
                    (need / 2, need - need / 2)
                } else {
                    (need - need / 2, need / 2)
                };
                out[i] = lo;
                out[i + 2] = hi;
            }
            Ok(out)
        }
        other => Err(node_err(
            node,
            format!("auto_pad `{other}` is not supported"),
        )),
    }
}

fn concat_shape(
    node: &NodeProto,
    shapes: &[Vec<usize>],
) -> Result<(usize, Vec<usize>), DetectorError> {
    let first = shapes
        .iter()
        .find(|s| s.iter().product::<usize>() > 0)
        .or(shapes.first())
        .ok_or_else(|| node_err(node, "no inputs"))?
        .clone();
    let axis = node
        .attr_i("axis")
        .ok_or_else(|| node_err(node, "axis is required"))?;
    let axis = norm_axis(axis, first.len())
        .ok_or_else(|| node_err(node, format!("axis {axis} out of range for {first:?}")))?;
    let mut out = first.clone();
    out[axis] = 0;
    for s in shapes {
        if s.iter().product::<usize>() == 0 && s.len() != first.len() {
            continue;
        }
        let same = s.len() == first.len()
            && s.iter()
                .zip(&first)
                .enumerate()
                .all(|(i, (a, b))| i == axis || a == b);
        if !same {
            return Err(node_err(
                node,
                format!("cannot concatenate {s:?} with {first:?} on axis {axis}"),
            ));
        }
        out[axis] += s[axis];
    }
    Ok((axis, out))
}

fn split_axis(node: &NodeProto, s: &[usize]) -> Result<usize, DetectorError> {
    let axis = node.attr_i("axis").unwrap_or(0);
    norm_axis(axis, s.len())
        .ok_or_else(|| node_err(node, format!("axis {axis} out of range for {s:?}")))
}

fn split_shapes(
    node: &NodeProto,
    s: &[usize],
    split_input: Option<Vec<i64>>,
    opset: i64,
) -> Result<Vec<Vec<usize>>, DetectorError> {
    let axis = split_axis(node, s)?;
    let n_out = node.output.len();
    let split = match split_input {
        Some(v) => to_usize(&v, node, "split")?,
        None => match node.attr_ints("split") {
            Some(v) if opset < 13 => to_usize(v, node, "split")?,
            _ => {
                if n_out == 0 || s[axis] % n_out != 0 {
                    return Err(node_err(
                        node,
                        format!("cannot split {} evenly into {n_out}", s[axis]),
                    ));
                }
                vec![s[axis] / n_out; n_out]
            }
        },
    };
    if split.len() != n_out || split.iter().sum::<usize>() != s[axis] {
        return Err(node_err(
            node,
            format!("split {split:?} does not cover axis {axis} of {s:?} with {n_out} outputs"),
        ));
    }
    Ok(split
        .iter()
        .map(|&k| {
            let mut o = s.to_vec();
            o[axis] = k;
            o
        })
        .collect())
}

fn transpose_perm(node: &NodeProto, rank: usize) -> Result<Vec<usize>, DetectorError> {
    let perm = match node.attr_ints("perm") {
        Some(p) => to_usize(p, node, "perm")?,
        None => (0..rank).rev().collect(),
    };
    let mut seen = vec![false; rank];
    if perm.len() != rank
        || perm
            .iter()
            .any(|&p| p >= rank || std::mem::replace(&mut seen[p], true))
    {
        return Err(node_err(
            node,
            format!("perm {perm:?} is not a permutation of {rank} axes"),
        ));
    }
    Ok(perm)
}

/// `(b, r, c)` when transposing `shape` by `perm` is `[b, r, c] -> [b, c, r]` after merging
/// axes that stay adjacent and dropping unit axes.
pub fn as_batched_2d(shape: &[usize], perm: &[usize]) -> Option<(usize, usize, usize)> {
    // Runs of output axes that are consecutive input axes: (first input axis, size).
    let mut groups: Vec<(usize, usize, usize)> = Vec::new(); // (start, end, size)
    for &p in perm.iter().filter(|&&p| shape[p] != 1) {
        match groups.last_mut() {
            Some(g) if g.1 == p || (g.1..p).all(|a| shape[a] == 1) && g.1 <= p => {
                g.1 = p + 1;
                g.2 *= shape[p];
            }
            _ => groups.push((p, p + 1, shape[p])),
        }
    }
    match groups[..] {
        [g1, g2] if g2.0 < g1.0 => Some((1, g2.2, g1.2)),
        [g0, g1, g2] if g0.0 < g2.0 && g2.0 < g1.0 => Some((g0.2, g2.2, g1.2)),
        _ => None,
    }
}

/// Output shape of the shape-only operators.
fn reshape_like(
    node: &NodeProto,
    op: &str,
    s: &[usize],
    arg: Option<&ConstTensor>,
    opset: i64,
) -> Result<Vec<usize>, DetectorError> {
    let n: usize = s.iter().product();
    let axes_of = |rank: usize| -> Result<Vec<usize>, DetectorError> {
        let raw: Vec<i64> = match (arg, node.attr_ints("axes")) {
            (Some(a), _) if opset >= 13 => a.to_i64(),
            (_, Some(a)) => a.to_vec(),
            _ => Vec::new(),
        };
        let mut v = raw
            .iter()
            .map(|&a| {
                norm_axis(a, rank).ok_or_else(|| node_err(node, format!("axis {a} out of range")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        v.sort_unstable();
        v.dedup();
        Ok(v)
    };
    match op {
        "Identity" => Ok(s.to_vec()),
        "Flatten" => {
            let axis = node.attr_i("axis").unwrap_or(1);
            let a = if axis < 0 {
                axis + s.len() as i64
            } else {
                axis
            };
            if !(0..=s.len() as i64).contains(&a) {
                return Err(node_err(node, format!("axis {axis} out of range")));
            }
            let outer: usize = s[..a as usize].iter().product();
            Ok(vec![outer, n / outer.max(1)])
        }
        "Squeeze" => {
            let axes = axes_of(s.len())?;
            if axes.is_empty() {
                return Ok(s.iter().copied().filter(|&d| d != 1).collect());
            }
            if let Some(&a) = axes.iter().find(|&&a| s[a] != 1) {
                return Err(node_err(node, format!("cannot squeeze axis {a} of {s:?}")));
            }
            Ok(s.iter()
                .enumerate()
                .filter(|(i, _)| !axes.contains(i))
                .map(|(_, &d)| d)
                .collect())
        }
        "Unsqueeze" => {
            let count = match (arg, node.attr_ints("axes")) {
                (Some(a), _) if opset >= 13 => a.len(),
                (_, Some(a)) => a.len(),
                _ => 0,
            };
            let rank = s.len() + count;
            let axes = axes_of(rank)?;
            let mut it = s.iter();
            Ok((0..rank)
                .map(|i| {
                    if axes.contains(&i) {
                        1
                    } else {
                        *it.next().unwrap_or(&1)
                    }
                })
                .collect())
        }
        _ => {
            let spec = arg
                .ok_or_else(|| node_err(node, "the target shape must be a constant"))?
                .to_i64();
            let mut out = Vec::with_capacity(spec.len());
            let mut infer = None;
            for (i, &d) in spec.iter().enumerate() {
                match d {
                    -1 if infer.is_none() => {
                        infer = Some(i);
                        out.push(1);
                    }
                    0 => out.push(
                        *s.get(i)
                            .ok_or_else(|| node_err(node, "0 refers past the input rank"))?,
                    ),
                    d if d > 0 => out.push(d as usize),
                    _ => return Err(node_err(node, format!("invalid target shape {spec:?}"))),
                }
            }
            let known: usize = out.iter().product();
            if let Some(i) = infer {
                if known == 0 || n % known != 0 {
                    return Err(node_err(node, format!("cannot reshape {s:?} to {spec:?}")));
                }
                out[i] = n / known;
            }
            if out.iter().product::<usize>() != n {
                return Err(node_err(
                    node,
                    format!("cannot reshape {s:?} ({n} values) to {spec:?}"),
                ));
            }
            Ok(out)
        }
    }
}

/// Evaluates a node on constants (plan-time folding).
fn fold(
    node: &NodeProto,
    op: &str,
    ins: &[Option<ConstTensor>],
    opset: i64,
) -> Result<Vec<ConstTensor>, DetectorError> {
    let get = |i: usize| -> Result<&ConstTensor, DetectorError> {
        ins.get(i)
            .and_then(|v| v.as_ref())
            .ok_or_else(|| node_err(node, format!("missing input {i}")))
    };
    let unary = |f: fn(f64) -> f64| -> Result<Vec<ConstTensor>, DetectorError> {
        let x = get(0)?;
        Ok(vec![x.like(
            x.shape.clone(),
            x.to_f64().into_iter().map(f).collect(),
        )])
    };
    match op {
        "Identity" | "Reshape" | "Flatten" | "Squeeze" | "Unsqueeze" => {
            let x = get(0)?;
            let arg = ins.get(1).and_then(|v| v.as_ref());
            let shape = reshape_like(node, op, &x.shape, arg, opset)?;
            Ok(vec![ConstTensor {
                shape,
                data: x.data.clone(),
            }])
        }
        "Floor" => unary(f64::floor),
        "Ceil" => unary(f64::ceil),
        "Sqrt" => unary(f64::sqrt),
        "Neg" => unary(|x| -x),
        "Relu" => unary(|x| x.max(0.0)),
        "Sigmoid" => unary(|x| 1.0 / (1.0 + (-x).exp())),
        "Cast" => {
            let x = get(0)?;
            let to = node
                .attr_i("to")
                .ok_or_else(|| node_err(node, "`to` is required"))?;
            Ok(vec![match to as i32 {
                data_type::FLOAT | data_type::DOUBLE => {
                    ConstTensor::f32(x.shape.clone(), x.to_f32())
                }
                data_type::INT64 | data_type::INT32 | data_type::INT8 | data_type::UINT8 => {
                    ConstTensor::i64(x.shape.clone(), x.to_i64())
                }
                data_type::BOOL => ConstTensor::i64(
                    x.shape.clone(),
                    x.to_f64().into_iter().map(|v| (v != 0.0) as i64).collect(),
                ),
                t => {
                    return Err(node_err(
                        node,
                        format!("cast to ONNX type {t} is not supported"),
                    ));
                }
            }])
        }
        "Add" | "Sub" | "Mul" | "Div" | "Pow" => {
            let (a, b) = (get(0)?, get(1)?);
            let out = broadcast_shape(&a.shape, &b.shape).ok_or_else(|| {
                node_err(
                    node,
                    format!("shapes {:?} and {:?} do not broadcast", a.shape, b.shape),
                )
            })?;
            let (ia, ib) = (
                broadcast_index(&a.shape, &out),
                broadcast_index(&b.shape, &out),
            );
            let (va, vb) = (a.to_f64(), b.to_f64());
            let int = !a.is_float() && !b.is_float();
            let v = ia
                .iter()
                .zip(&ib)
                .map(|(&i, &j)| {
                    let (x, y) = (va[i], vb[j]);
                    match op {
                        "Add" => x + y,
                        "Sub" => x - y,
                        "Mul" => x * y,
                        "Div" if int => (x / y).trunc(),
                        "Div" => x / y,
                        _ => x.powf(y),
                    }
                })
                .collect();
            Ok(vec![a.like(out, v)])
        }
        "ConstantOfShape" => {
            let shape = to_usize(&get(0)?.to_i64(), node, "shape")?;
            let n: usize = shape.iter().product();
            let value = match node.attr("value").and_then(|a| a.t.as_ref()) {
                Some(t) => from_proto(t, "ConstantOfShape value")?,
                None => ConstTensor::f32(vec![1], vec![0.0]),
            };
            let v = value.to_f64().first().copied().unwrap_or(0.0);
            Ok(vec![value.like(shape, vec![v; n])])
        }
        "Concat" => {
            let xs: Vec<&ConstTensor> = (0..ins.len()).map(get).collect::<Result<_, _>>()?;
            let shapes: Vec<Vec<usize>> = xs.iter().map(|x| x.shape.clone()).collect();
            let (axis, out) = concat_shape(node, &shapes)?;
            let float = xs.iter().any(|x| x.is_float());
            let outer: usize = out[..axis].iter().product();
            let mut v = Vec::new();
            for o in 0..outer {
                for x in &xs {
                    if x.shape.len() != out.len() {
                        continue;
                    }
                    let chunk: usize = x.shape[axis..].iter().product();
                    v.extend_from_slice(&x.to_f64()[o * chunk..(o + 1) * chunk]);
                }
            }
            let proto = if float {
                ConstTensor::f32(vec![], vec![])
            } else {
                ConstTensor::i64(vec![], vec![])
            };
            Ok(vec![proto.like(out, v)])
        }
        "Transpose" => {
            let x = get(0)?;
            let perm = transpose_perm(node, x.shape.len())?;
            let (out, idx) = transpose_index(&x.shape, &perm);
            Ok(vec![x.select(out, &idx)])
        }
        "Gather" => {
            let (x, ind) = (get(0)?, get(1)?);
            let axis = node.attr_i("axis").unwrap_or(0);
            let axis = norm_axis(axis, x.shape.len()).ok_or_else(|| {
                node_err(node, format!("axis {axis} out of range for {:?}", x.shape))
            })?;
            let d = x.shape[axis];
            let ids = ind
                .to_i64()
                .into_iter()
                .map(|i| {
                    let j = if i < 0 { i + d as i64 } else { i };
                    usize::try_from(j)
                        .ok()
                        .filter(|&j| j < d)
                        .ok_or_else(|| node_err(node, format!("index {i} out of range {d}")))
                })
                .collect::<Result<Vec<_>, _>>()?;
            let outer: usize = x.shape[..axis].iter().product();
            let inner: usize = x.shape[axis + 1..].iter().product();
            let mut idx = Vec::with_capacity(outer * ids.len() * inner);
            for o in 0..outer {
                for &j in &ids {
                    idx.extend((0..inner).map(|k| (o * d + j) * inner + k));
                }
            }
            let mut shape = x.shape[..axis].to_vec();
            shape.extend_from_slice(&ind.shape);
            shape.extend_from_slice(&x.shape[axis + 1..]);
            Ok(vec![x.select(shape, &idx)])
        }
        "Slice" => {
            let x = get(0)?;
            let rank = x.shape.len();
            let (starts, ends, axes, steps) = if opset < 10 {
                (
                    node.attr_ints("starts").unwrap_or(&[]).to_vec(),
                    node.attr_ints("ends").unwrap_or(&[]).to_vec(),
                    node.attr_ints("axes").map(<[i64]>::to_vec),
                    None,
                )
            } else {
                (
                    get(1)?.to_i64(),
                    get(2)?.to_i64(),
                    ins.get(3).and_then(|v| v.as_ref()).map(|c| c.to_i64()),
                    ins.get(4).and_then(|v| v.as_ref()).map(|c| c.to_i64()),
                )
            };
            let axes = axes.unwrap_or_else(|| (0..starts.len() as i64).collect());
            let steps = steps.unwrap_or_else(|| vec![1; starts.len()]);
            if ends.len() != starts.len()
                || axes.len() != starts.len()
                || steps.len() != starts.len()
            {
                return Err(node_err(
                    node,
                    "starts, ends, axes and steps differ in length",
                ));
            }
            // Per axis: the list of source coordinates.
            let mut coords: Vec<Vec<usize>> = x.shape.iter().map(|&d| (0..d).collect()).collect();
            for k in 0..starts.len() {
                let a = norm_axis(axes[k], rank)
                    .ok_or_else(|| node_err(node, format!("axis {} out of range", axes[k])))?;
                let d = x.shape[a] as i64;
                let step = steps[k];
                if step == 0 {
                    return Err(node_err(node, "step 0"));
                }
                let clampi = |v: i64, lo: i64, hi: i64| v.clamp(lo, hi);
                let norm = |v: i64| if v < 0 { v + d } else { v };
                let mut out = Vec::new();
                if step > 0 {
                    let (s, e) = (clampi(norm(starts[k]), 0, d), clampi(norm(ends[k]), 0, d));
                    let mut i = s;
                    while i < e {
                        out.push(i as usize);
                        i += step;
                    }
                } else {
                    let (s, e) = (
                        clampi(norm(starts[k]), -1, d - 1),
                        clampi(norm(ends[k]), -1, d - 1),
                    );
                    let mut i = s;
                    while i > e {
                        out.push(i as usize);
                        i += step;
                    }
                }
                coords[a] = out;
            }
            let shape: Vec<usize> = coords.iter().map(Vec::len).collect();
            let st = strides(&x.shape);
            let mut idx = vec![0usize];
            for (a, c) in coords.iter().enumerate() {
                let sa = st[a];
                idx = idx
                    .iter()
                    .flat_map(|&base| c.iter().map(move |&j| base + j * sa))
                    .collect();
            }
            Ok(vec![x.select(shape, &idx)])
        }
        "Split" => {
            let x = get(0)?;
            let split = ins.get(1).and_then(|v| v.as_ref()).map(|c| c.to_i64());
            let outs = split_shapes(node, &x.shape, split, opset)?;
            let axis = split_axis(node, &x.shape)?;
            let outer: usize = x.shape[..axis].iter().product();
            let inner: usize = x.shape[axis + 1..].iter().product();
            let mut off = 0;
            let mut res = Vec::new();
            for s in outs {
                let k = s[axis];
                let mut idx = Vec::new();
                for o in 0..outer {
                    idx.extend((0..k * inner).map(|i| (o * x.shape[axis] + off) * inner + i));
                }
                off += k;
                res.push(x.select(s, &idx));
            }
            Ok(res)
        }
        _ => Err(DetectorError::UnsupportedOp {
            node: node.label(),
            supported: RUNTIME_OPS.into(),
        }),
    }
}

/// Output shape and, per output element, the source flat index of a transpose.
pub fn transpose_index(shape: &[usize], perm: &[usize]) -> (Vec<usize>, Vec<usize>) {
    let out: Vec<usize> = perm.iter().map(|&p| shape[p]).collect();
    let st = strides(shape);
    let ost = strides(&out);
    let n: usize = out.iter().product();
    let idx = (0..n)
        .map(|flat| {
            perm.iter()
                .enumerate()
                .map(|(d, &p)| (flat / ost[d]) % out[d] * st[p])
                .sum()
        })
        .collect();
    (out, idx)
}

/// Folds Conv + activation into the Conv: Sigmoid then Mul by the Conv output (SiLU), Relu or
/// Sigmoid alone. Only when the Conv output has no other reader and is not a graph output.
/// Returns how many activations were fused.
fn fuse_activations(steps: &mut Vec<Step>, keep: &[ValueId]) -> usize {
    let mut readers: HashMap<ValueId, Vec<usize>> = HashMap::new();
    for (i, s) in steps.iter().enumerate() {
        for &v in &s.inputs {
            readers.entry(v).or_default().push(i);
        }
    }
    let only = |v: ValueId, n: usize| -> Option<Vec<usize>> {
        if keep.contains(&v) {
            return None;
        }
        let r = readers.get(&v)?;
        (r.len() == n).then(|| r.clone())
    };
    let mut dead = vec![false; steps.len()];
    let mut fused = 0;
    for c in 0..steps.len() {
        let Op::Conv(p) = &steps[c].op else { continue };
        if p.act != Act::None {
            continue;
        }
        let v = steps[c].outputs[0];
        let mut change: Option<(Act, ValueId, Vec<usize>)> = None;
        if let Some(r) = only(v, 2) {
            let (a, b) = (r[0], r[1]);
            for (s, m) in [(a, b), (b, a)] {
                let is_sig = matches!(steps[s].op, Op::Act(Act::Sigmoid));
                let is_mul = matches!(
                    steps[m].op,
                    Op::Binary {
                        kind: BinKind::Mul,
                        bcast: Bcast::Same
                    }
                );
                if is_sig && is_mul && s < m {
                    let so = steps[s].outputs[0];
                    let mi = &steps[m].inputs;
                    if only(so, 1).is_some_and(|x| x == [m])
                        && (mi[..] == [v, so] || mi[..] == [so, v])
                    {
                        change = Some((Act::Silu, steps[m].outputs[0], vec![s, m]));
                        break;
                    }
                }
            }
        } else if let Some(r) = only(v, 1) {
            if let Op::Act(a) = steps[r[0]].op {
                change = Some((a, steps[r[0]].outputs[0], vec![r[0]]));
            }
        }
        if let Some((act, out, gone)) = change {
            if let Op::Conv(p) = &mut steps[c].op {
                p.act = act;
            }
            steps[c].outputs[0] = out;
            for g in gone {
                dead[g] = true;
            }
            fused += 1;
        }
    }
    let mut i = 0;
    steps.retain(|_| {
        i += 1;
        !dead[i - 1]
    });
    fused
}

/// Liveness-based buffer sharing: a value takes the smallest free buffer that fits (or grows
/// the largest free one); a buffer returns to the pool after the last step that reads it.
fn assign_buffers(
    values: &[Value],
    steps: &[Step],
    input: ValueId,
    keep: &[ValueId],
) -> (Vec<Slot>, Vec<usize>) {
    let mut slots = vec![Slot::Unused; values.len()];
    let mut last = vec![None::<usize>; values.len()];
    for (i, s) in steps.iter().enumerate() {
        for &v in &s.inputs {
            last[v] = Some(i);
        }
    }
    // The input keeps its own buffer so a run can be repeated without refilling it.
    for &k in keep.iter().chain([&input]) {
        last[k] = Some(usize::MAX);
    }
    for (v, val) in values.iter().enumerate() {
        if val.init.is_some() {
            slots[v] = Slot::Const;
        }
    }
    let mut lens: Vec<usize> = Vec::new();
    let mut free: Vec<usize> = Vec::new();
    let take = |len: usize, lens: &mut Vec<usize>, free: &mut Vec<usize>| -> usize {
        let fit = free
            .iter()
            .enumerate()
            .filter(|(_, b)| lens[**b] >= len)
            .min_by_key(|(_, b)| lens[**b])
            .map(|(i, _)| i);
        let pick = fit.or_else(|| {
            free.iter()
                .enumerate()
                .max_by_key(|(_, b)| lens[**b])
                .map(|(i, _)| i)
        });
        match pick {
            Some(i) => {
                let b = free.swap_remove(i);
                lens[b] = lens[b].max(len);
                b
            }
            None => {
                lens.push(len);
                lens.len() - 1
            }
        }
    };
    let b = take(values[input].len(), &mut lens, &mut free);
    slots[input] = Slot::Buf(b);
    if last[input].is_none() {
        free.push(b);
    }
    for (i, s) in steps.iter().enumerate() {
        // A reshape whose input dies here takes over the input's buffer: no copy at run time.
        if let (Op::Copy, [src], [dst]) = (&s.op, &s.inputs[..], &s.outputs[..])
            && let Slot::Buf(b) = slots[*src]
            && last[*src] == Some(i)
        {
            slots[*dst] = Slot::Buf(b);
            if last[*dst].is_none() {
                free.push(b);
            }
            continue;
        }
        for &o in &s.outputs {
            let b = take(values[o].len(), &mut lens, &mut free);
            slots[o] = Slot::Buf(b);
        }
        let mut released: Vec<ValueId> = s.inputs.clone();
        released.extend(s.outputs.iter().filter(|&&o| last[o].is_none()));
        released.sort_unstable();
        released.dedup();
        for v in released {
            if let Slot::Buf(b) = slots[v]
                && (last[v] == Some(i) || last[v].is_none())
            {
                free.push(b);
            }
        }
    }
    (slots, lens)
}
