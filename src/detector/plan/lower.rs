//! Lowering: each ONNX node becomes either a plan-time constant (folded) or a runtime [`Step`]
//! with its output shapes inferred.

use std::collections::HashMap;

use super::fold::fold;
use super::node::{RUNTIME_OPS, node_err};
use super::shapes::{
    concat_shape, repeat_run, reshape_like, split_axis, split_shapes, transpose_perm,
};
use crate::detector::DetectorError;
use crate::detector::activation::Act;
use crate::detector::ir::{Bcast, BinKind, MAX_RANK, Op, Step, Value, ValueId};
use crate::detector::onnx::NodeProto;
use crate::detector::tensor::{
    ConstTensor, as_batched_2d, broadcast_index, broadcast_shape, from_proto,
};

/// A value during planning: known data, or a runtime tensor.
#[derive(Clone, Debug)]
pub(super) enum Val {
    Const(ConstTensor),
    Rt(ValueId),
}

pub(super) struct Planner {
    pub(super) values: Vec<Value>,
    pub(super) steps: Vec<Step>,
    pub(super) env: HashMap<String, Val>,
    pub(super) folded: usize,
}

impl Planner {
    pub(super) fn new_value(
        &mut self,
        name: &str,
        shape: Vec<usize>,
        init: Option<Vec<f32>>,
    ) -> ValueId {
        self.values.push(Value {
            name: name.to_string(),
            shape,
            init,
        });
        self.values.len() - 1
    }

    /// Input `i` of `node`, `None` when absent or given as "".
    pub(super) fn input(&self, node: &NodeProto, i: usize) -> Result<Option<Val>, DetectorError> {
        match node.input.get(i).map(String::as_str) {
            None | Some("") => Ok(None),
            Some(name) => {
                self.env.get(name).cloned().map(Some).ok_or_else(|| {
                    node_err(node, format!("input `{name}` is not defined before it"))
                })
            }
        }
    }

    pub(super) fn req_input(&self, node: &NodeProto, i: usize) -> Result<Val, DetectorError> {
        self.input(node, i)?
            .ok_or_else(|| node_err(node, format!("missing input {i}")))
    }

    pub(super) fn const_input(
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

    pub(super) fn shape_of(&self, v: &Val) -> Vec<usize> {
        match v {
            Val::Const(c) => c.shape.clone(),
            Val::Rt(id) => self.values[*id].shape.clone(),
        }
    }

    /// A runtime value for `v`, materialising a constant when a step reads it.
    pub(super) fn rt(&mut self, v: &Val, name: &str) -> ValueId {
        match v {
            Val::Rt(id) => *id,
            Val::Const(c) => self.new_value(name, c.shape.clone(), Some(c.to_f32())),
        }
    }

    pub(super) fn output_name(node: &NodeProto, i: usize) -> Result<&str, DetectorError> {
        node.output
            .get(i)
            .map(String::as_str)
            .ok_or_else(|| node_err(node, format!("missing output {i}")))
    }

    pub(super) fn set_const(
        &mut self,
        node: &NodeProto,
        c: ConstTensor,
    ) -> Result<(), DetectorError> {
        let name = Self::output_name(node, 0)?.to_string();
        self.env.insert(name, Val::Const(c));
        self.folded += 1;
        Ok(())
    }

    pub(super) fn push_step(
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

    pub(super) fn node(&mut self, node: &NodeProto, opset: i64) -> Result<(), DetectorError> {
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
                if s.len() > MAX_RANK {
                    return Err(node_err(
                        node,
                        format!("rank {} is above {}", s.len(), MAX_RANK),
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

    pub(super) fn binary(&mut self, node: &NodeProto, op: &str) -> Result<(), DetectorError> {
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
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detector::onnx::TensorProto;
    use crate::detector::plan::test_graph::{
        f32_tensor, i64_tensor, int, ints, node, out_shape, plan,
    };

    /// The error of planning one node `name` of type `op` on an input `x` of `dims`, with the
    /// node's label checked.
    fn one_node_error(
        name: &str,
        op: &str,
        inputs: &[&str],
        init: Vec<TensorProto>,
        dims: &[i64],
    ) -> String {
        let e = plan(
            vec![node(name, op, inputs, &["y"], vec![])],
            init,
            dims,
            &["y"],
        )
        .unwrap_err();
        let label = match &e {
            DetectorError::Node { node, .. } | DetectorError::UnsupportedOp { node, .. } => node,
            other => panic!("not a node error: {other}"),
        };
        assert_eq!(label, &format!("{name} ({op})"));
        e.to_string()
    }

    #[test]
    fn errors_name_the_node() {
        let e = one_node_error("bn", "BatchNormalization", &["x"], vec![], &[1, 2, 2, 2]);
        assert!(e.contains("Conv"), "lists what is supported: {e}");
        let e = one_node_error("a", "Add", &["x", "nowhere"], vec![], &[1, 2]);
        assert!(e.contains("`nowhere` is not defined"), "{e}");
        // Weights computed at run time.
        let e = one_node_error("c", "Conv", &["x", "x"], vec![], &[1, 1, 1, 1]);
        assert!(e.contains("must be a constant"), "{e}");
        let k = vec![f32_tensor("k", &[3], &[1.0; 3])];
        let e = one_node_error("m", "Mul", &["x", "k"], k, &[1, 2]);
        assert!(e.contains("do not broadcast"), "{e}");
    }

    #[test]
    fn binary_broadcasts_are_classified() {
        let case = |k: TensorProto| {
            let p = plan(
                vec![node("m", "Mul", &["x", "k"], &["y"], vec![])],
                vec![k],
                &[1, 4, 2, 3],
                &["y"],
            )
            .unwrap();
            assert_eq!(out_shape(&p, "y"), [1, 4, 2, 3]);
            match &p.steps[0].op {
                Op::Binary { kind, bcast } => {
                    assert_eq!(*kind, BinKind::Mul);
                    bcast.clone()
                }
                other => panic!("{other:?}"),
            }
        };
        assert!(matches!(
            case(f32_tensor("k", &[1, 4, 2, 3], &[1.0; 24])),
            Bcast::Same
        ));
        assert!(matches!(
            case(f32_tensor("k", &[1], &[2.0])),
            Bcast::ScalarB
        ));
        assert!(matches!(
            case(f32_tensor("k", &[4, 1, 1], &[1.0; 4])),
            Bcast::RepeatB(6)
        ));
        match case(f32_tensor("k", &[3], &[1.0; 3])) {
            Bcast::Index(a, b) => {
                assert_eq!(a, (0..24).collect::<Vec<u32>>());
                assert_eq!(&b[..6], &[0, 1, 2, 0, 1, 2]);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn data_movement_shapes() {
        // Transpose as the Detect head writes it: a batched 2-D transpose.
        let p = plan(
            vec![node(
                "t",
                "Transpose",
                &["x"],
                &["y"],
                vec![ints("perm", &[0, 1, 3, 4, 2])],
            )],
            vec![],
            &[1, 3, 85, 4, 5],
            &["y"],
        )
        .unwrap();
        assert_eq!(out_shape(&p, "y"), [1, 3, 4, 5, 85]);
        let Op::Transpose { batched, .. } = &p.steps[0].op else {
            panic!()
        };
        assert_eq!(*batched, Some((3, 85, 20)));
        // Slice on a runtime value becomes a gather of the selected elements.
        let p = plan(
            vec![node("s", "Slice", &["x", "st", "en", "ax"], &["y"], vec![])],
            vec![
                i64_tensor("st", &[1]),
                i64_tensor("en", &[3]),
                i64_tensor("ax", &[1]),
            ],
            &[2, 4],
            &["y"],
        )
        .unwrap();
        assert_eq!(out_shape(&p, "y"), [2, 2]);
        let Op::Gather { index } = &p.steps[0].op else {
            panic!()
        };
        assert_eq!(index, &[1, 2, 5, 6]);
        // Split (sizes as an input at opset 13) and Concat.
        let p = plan(
            vec![
                node("sp", "Split", &["x", "sizes"], &["a", "b"], vec![]),
                node("cat", "Concat", &["b", "a"], &["c"], vec![int("axis", 0)]),
            ],
            vec![i64_tensor("sizes", &[1, 3])],
            &[4, 2],
            &["a", "c"],
        )
        .unwrap();
        assert_eq!(out_shape(&p, "a"), [1, 2]);
        assert_eq!(out_shape(&p, "c"), [4, 2]);
        assert!(matches!(p.steps[1].op, Op::Concat { axis: 0 }));
        let p = plan(
            vec![node("gap", "GlobalAveragePool", &["x"], &["y"], vec![])],
            vec![],
            &[1, 3, 5, 7],
            &["y"],
        )
        .unwrap();
        assert_eq!(out_shape(&p, "y"), [1, 3, 1, 1]);
    }

    #[test]
    fn a_constant_output_is_rejected() {
        let e = plan(
            vec![node("n", "Neg", &["k"], &["y"], vec![])],
            vec![f32_tensor("k", &[1], &[1.0])],
            &[1],
            &["y"],
        )
        .unwrap_err();
        assert!(e.to_string().contains("output `y` is a constant"), "{e}");
    }
}
