//! Planning: an ONNX graph becomes a static list of kernel steps for one fixed input shape.
//!
//! Planning runs once per model and size, so it is written for clarity, not speed. The passes,
//! in order:
//! - [`lower`] walks the nodes: every node whose inputs are all known (initializers, `Constant`,
//!   `Shape` of a value whose shape is fixed) is evaluated by [`fold`], which folds the
//!   Shape/Gather/Slice/Cast/Floor/Unsqueeze/Concat chains exporters emit for Resize and Reshape
//!   targets into plain constants; every other node gets its output shapes inferred ([`shapes`],
//!   and [`spatial`] for the ops with a window or weights) and becomes a [`Step`];
//! - [`fuse`]: Conv followed by its activation (Sigmoid + Mul = SiLU, Relu, Sigmoid) becomes one
//!   step;
//! - [`memory`]: buffers are assigned by liveness so the engine allocates them once and reuses
//!   them.
//!
//! Errors name the node (`name (op_type)`) and say what is wrong with it.

mod fold;
mod fuse;
mod lower;
mod memory;
mod node;
mod shapes;
mod spatial;
#[cfg(test)]
mod test_graph;

use std::collections::HashMap;

use super::DetectorError;
use super::ir::{Op, Slot, Step, Value, ValueId};
use super::onnx::{ModelProto, data_type};
use super::tensor::from_proto;
use fuse::fuse_activations;
use lower::{Planner, Val};
use memory::assign_buffers;

pub use node::RUNTIME_OPS;

/// Planning choices.
#[derive(Clone, Debug, Default)]
pub struct PlanOptions {
    /// Input height and width; `None` keeps the model's declared size.
    pub input_hw: Option<(usize, usize)>,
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
