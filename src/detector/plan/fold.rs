//! Plan-time evaluation of a node whose inputs are all constants.

use super::node::{RUNTIME_OPS, node_err, to_usize};
use super::shapes::{concat_shape, reshape_like, split_axis, split_shapes, transpose_perm};
use crate::detector::DetectorError;
use crate::detector::onnx::{NodeProto, data_type};
use crate::detector::tensor::{
    ConstTensor, broadcast_index, broadcast_shape, from_proto, norm_axis, strides, transpose_index,
};

/// Evaluates a node on constants (plan-time folding).
pub(super) fn fold(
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detector::ir::Op;
    use crate::detector::plan::test_graph::{
        f32_tensor, i64_scalar, i64_tensor, int, ints, node, plan,
    };

    fn ints_of(v: &[i64]) -> Option<ConstTensor> {
        Some(ConstTensor::i64(vec![v.len()], v.to_vec()))
    }

    #[test]
    fn slice_with_negative_steps_and_clamped_bounds() {
        let n = node("sl", "Slice", &[], &["y"], vec![]);
        let x = ConstTensor::i64(vec![10], (0..10).collect());
        let ins = [
            Some(x),
            ints_of(&[-1]),
            ints_of(&[-100]),
            ints_of(&[0]),
            ints_of(&[-2]),
        ];
        let out = fold(&n, "Slice", &ins, 13).unwrap().remove(0);
        assert_eq!(out.to_i64(), [9, 7, 5, 3, 1]);
        let mut zero_step = ins.clone();
        zero_step[4] = ints_of(&[0]);
        let e = fold(&n, "Slice", &zero_step, 13).unwrap_err().to_string();
        assert!(e.contains("sl (Slice)") && e.contains("step 0"), "{e}");
    }

    #[test]
    fn gather_on_an_inner_axis_with_a_negative_index() {
        let n = node("g", "Gather", &[], &["y"], vec![int("axis", 1)]);
        let x = ConstTensor::i64(vec![2, 3], vec![0, 1, 2, 10, 11, 12]);
        let ins = [Some(x), Some(ConstTensor::i64(vec![], vec![-1]))];
        let out = fold(&n, "Gather", &ins, 13).unwrap().remove(0);
        assert_eq!((out.shape.clone(), out.to_i64()), (vec![2], vec![2, 12]));
        let ins = [ins[0].clone(), Some(ConstTensor::i64(vec![], vec![3]))];
        assert!(fold(&n, "Gather", &ins, 13).is_err());
    }

    #[test]
    fn integer_division_truncates_and_cast_converts() {
        let d = node("d", "Div", &[], &["y"], vec![]);
        let ins = [ints_of(&[7, -7]), ints_of(&[2, 2])];
        assert_eq!(fold(&d, "Div", &ins, 13).unwrap()[0].to_i64(), [3, -3]);
        let f = [
            Some(ConstTensor::f32(vec![2], vec![7.0, -7.0])),
            Some(ConstTensor::f32(vec![1], vec![2.0])),
        ];
        assert_eq!(fold(&d, "Div", &f, 13).unwrap()[0].to_f32(), [3.5, -3.5]);
        let c = node("c", "Cast", &[], &["y"], vec![int("to", 7)]);
        let x = [Some(ConstTensor::f32(vec![2], vec![2.9, -2.9]))];
        let out = fold(&c, "Cast", &x, 13).unwrap().remove(0);
        assert!(!out.is_float());
        assert_eq!(out.to_i64(), [2, -2]);
    }

    #[test]
    fn concat_and_split_of_constants() {
        let c = node("c", "Concat", &[], &["y"], vec![int("axis", 0)]);
        let out = fold(&c, "Concat", &[ints_of(&[1, 2]), ints_of(&[3])], 13).unwrap();
        assert_eq!(out[0].to_i64(), [1, 2, 3]);
        let s = node("s", "Split", &[], &["a", "b"], vec![int("axis", 1)]);
        let x = ConstTensor::i64(vec![2, 4], (0..8).collect());
        let out = fold(&s, "Split", &[Some(x)], 13).unwrap();
        assert_eq!(out[0].to_i64(), [0, 1, 4, 5]);
        assert_eq!(out[1].to_i64(), [2, 3, 6, 7]);
    }

    #[test]
    fn an_op_without_a_folding_rule_is_named() {
        let n = node("bn", "BatchNormalization", &[], &["y"], vec![]);
        let x = Some(ConstTensor::f32(vec![1], vec![1.0]));
        let e = fold(&n, "BatchNormalization", &[x], 13).unwrap_err();
        assert!(
            matches!(&e, DetectorError::UnsupportedOp { node, .. } if node == "bn (BatchNormalization)")
        );
    }

    #[test]
    fn a_shape_chain_folds_into_the_reshape_target() {
        // Reshape x [1, 2, 3, 4] to [Shape(x)[0], -1], as exporters write flatten.
        let nodes = vec![
            node("shape", "Shape", &["x"], &["s"], vec![]),
            node("g", "Gather", &["s", "zero"], &["n"], vec![int("axis", 0)]),
            node("u", "Unsqueeze", &["n", "axes"], &["n1"], vec![]),
            node(
                "cat",
                "Concat",
                &["n1", "minus1"],
                &["target"],
                vec![int("axis", 0)],
            ),
            node("r", "Reshape", &["x", "target"], &["y"], vec![]),
        ];
        let init = vec![
            i64_scalar("zero", 0),
            i64_tensor("axes", &[0]),
            i64_tensor("minus1", &[-1]),
        ];
        let p = plan(nodes, init, &[1, 2, 3, 4], &["y"]).unwrap();
        assert_eq!(p.stats.folded_nodes, 4);
        assert_eq!(p.steps.len(), 1);
        assert!(matches!(p.steps[0].op, Op::Copy));
        assert_eq!(p.values[p.outputs[0].1].shape, [1, 24]);
    }

    #[test]
    fn constant_weight_arithmetic_folds_into_the_conv() {
        // Conv weights given as w * 2 (a constant Mul): the Conv reads the product.
        let nodes = vec![
            node("scale", "Mul", &["w", "two"], &["w2"], vec![]),
            node(
                "c",
                "Conv",
                &["x", "w2"],
                &["y"],
                vec![ints("pads", &[0, 0, 0, 0])],
            ),
        ];
        let init = vec![
            f32_tensor("w", &[2, 1, 1, 1], &[1.5, -0.25]),
            f32_tensor("two", &[], &[2.0]),
        ];
        let p = plan(nodes, init, &[1, 1, 2, 2], &["y"]).unwrap();
        assert_eq!(p.stats.folded_nodes, 1);
        let [step] = &p.steps[..] else {
            panic!("{:?}", p.steps)
        };
        let Op::Conv(c) = &step.op else {
            panic!("{:?}", step.op)
        };
        assert_eq!(c.weight, [3.0, -0.5]);
        assert_eq!(p.values[p.outputs[0].1].shape, [1, 2, 2, 2]);
    }
}
