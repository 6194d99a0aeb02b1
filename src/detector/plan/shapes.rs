//! Shape inference of the shape-only and data-movement operators (shared by lowering and
//! folding): broadcasting runs, padding, concatenation, split, transpose and reshape targets.

use super::node::{node_err, to_usize};
use crate::detector::DetectorError;
use crate::detector::onnx::NodeProto;
use crate::detector::tensor::{ConstTensor, norm_axis};

/// `Some(inner)` when `small`, right-aligned to `out`, equals `out` on its leading axes and is 1
/// on the rest: each of its values then covers `inner` consecutive output elements.
pub(super) fn repeat_run(small: &[usize], out: &[usize]) -> Option<usize> {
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
pub(super) fn conv_pads(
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

pub(super) fn concat_shape(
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

pub(super) fn split_axis(node: &NodeProto, s: &[usize]) -> Result<usize, DetectorError> {
    let axis = node.attr_i("axis").unwrap_or(0);
    norm_axis(axis, s.len())
        .ok_or_else(|| node_err(node, format!("axis {axis} out of range for {s:?}")))
}

pub(super) fn split_shapes(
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

pub(super) fn transpose_perm(node: &NodeProto, rank: usize) -> Result<Vec<usize>, DetectorError> {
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

/// Output shape of the shape-only operators.
pub(super) fn reshape_like(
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detector::plan::test_graph::{int, ints, node, string};

    fn err_text(e: DetectorError) -> String {
        e.to_string()
    }

    #[test]
    fn concat_adds_the_axis_and_names_the_node_on_mismatch() {
        let n = node("cat", "Concat", &[], &["y"], vec![int("axis", -3)]);
        let (axis, out) = concat_shape(&n, &[vec![1, 2, 4, 4], vec![1, 3, 4, 4]]).unwrap();
        assert_eq!((axis, out), (1, vec![1, 5, 4, 4]));
        // An empty input of another rank is skipped.
        let (_, out) = concat_shape(&n, &[vec![0], vec![1, 3, 4, 4]]).unwrap();
        assert_eq!(out, [1, 3, 4, 4]);
        let e = concat_shape(&n, &[vec![1, 2, 4, 4], vec![1, 3, 5, 4]]).unwrap_err();
        assert!(err_text(e).contains("cat (Concat)"));
    }

    #[test]
    fn split_even_by_attribute_and_by_input() {
        let n = node("sp", "Split", &[], &["a", "b", "c"], vec![int("axis", 1)]);
        let s = [1, 6, 2];
        assert_eq!(
            split_shapes(&n, &s, None, 13).unwrap(),
            [vec![1, 2, 2], vec![1, 2, 2], vec![1, 2, 2]]
        );
        assert_eq!(
            split_shapes(&n, &s, Some(vec![1, 2, 3]), 13).unwrap(),
            [vec![1, 1, 2], vec![1, 2, 2], vec![1, 3, 2]]
        );
        let old = node(
            "sp",
            "Split",
            &[],
            &["a", "b"],
            vec![int("axis", 1), ints("split", &[4, 2])],
        );
        assert_eq!(
            split_shapes(&old, &s, None, 11).unwrap(),
            [vec![1, 4, 2], vec![1, 2, 2]]
        );
        let e = split_shapes(&n, &[1, 7, 2], None, 13).unwrap_err();
        assert!(err_text(e).contains("sp (Split)"));
        assert!(split_shapes(&n, &s, Some(vec![1, 1, 1]), 13).is_err());
    }

    #[test]
    fn transpose_perm_defaults_to_reversal_and_rejects_non_permutations() {
        let n = node("t", "Transpose", &[], &["y"], vec![]);
        assert_eq!(transpose_perm(&n, 3).unwrap(), [2, 1, 0]);
        for bad in [&[0, 0, 1][..], &[0, 1], &[0, 1, 3]] {
            let n = node("t", "Transpose", &[], &["y"], vec![ints("perm", bad)]);
            assert!(err_text(transpose_perm(&n, 3).unwrap_err()).contains("t (Transpose)"));
        }
    }

    #[test]
    fn reshape_family_shapes() {
        let s = [2, 3, 4];
        let r = node("r", "Reshape", &[], &["y"], vec![]);
        let spec = ConstTensor::i64(vec![2], vec![0, -1]);
        assert_eq!(
            reshape_like(&r, "Reshape", &s, Some(&spec), 13).unwrap(),
            [2, 12]
        );
        let bad = ConstTensor::i64(vec![2], vec![5, -1]);
        assert!(reshape_like(&r, "Reshape", &s, Some(&bad), 13).is_err());
        assert!(reshape_like(&r, "Reshape", &s, None, 13).is_err());
        let f = node("f", "Flatten", &[], &["y"], vec![int("axis", 2)]);
        assert_eq!(reshape_like(&f, "Flatten", &s, None, 13).unwrap(), [6, 4]);
        let sq = node("q", "Squeeze", &[], &["y"], vec![]);
        assert_eq!(
            reshape_like(&sq, "Squeeze", &[1, 3, 1, 2], None, 13).unwrap(),
            [3, 2]
        );
        let axes = ConstTensor::i64(vec![1], vec![-1]);
        assert_eq!(
            reshape_like(&sq, "Squeeze", &[1, 3, 1], Some(&axes), 13).unwrap(),
            [1, 3]
        );
        let e = reshape_like(&sq, "Squeeze", &[1, 3], Some(&axes), 13).unwrap_err();
        assert!(err_text(e).contains("q (Squeeze)"));
        let un = node("u", "Unsqueeze", &[], &["y"], vec![ints("axes", &[0, 3])]);
        assert_eq!(
            reshape_like(&un, "Unsqueeze", &[3, 4], None, 11).unwrap(),
            [1, 3, 4, 1]
        );
        let axes = ConstTensor::i64(vec![1], vec![1]);
        assert_eq!(
            reshape_like(&un, "Unsqueeze", &[3, 4], Some(&axes), 13).unwrap(),
            [3, 1, 4]
        );
    }

    #[test]
    fn same_padding_splits_the_odd_pixel_as_asked() {
        let pads = |mode: &str, hw: usize, k: usize, s: usize| {
            let n = node("c", "Conv", &[], &["y"], vec![string("auto_pad", mode)]);
            conv_pads(&n, [hw, hw], [k, k], [s, s], [1, 1]).unwrap()
        };
        assert_eq!(pads("SAME_UPPER", 5, 3, 2), [1, 1, 1, 1]);
        assert_eq!(pads("SAME_UPPER", 4, 2, 1), [0, 0, 1, 1]);
        assert_eq!(pads("SAME_LOWER", 4, 2, 1), [1, 1, 0, 0]);
        assert_eq!(pads("VALID", 4, 3, 1), [0; 4]);
        let n = node("c", "Conv", &[], &["y"], vec![ints("pads", &[1, 2, 3, 4])]);
        assert_eq!(
            conv_pads(&n, [8, 8], [3, 3], [1, 1], [1, 1]).unwrap(),
            [1, 2, 3, 4]
        );
        let n = node("c", "Conv", &[], &["y"], vec![ints("pads", &[1, 1])]);
        assert!(conv_pads(&n, [8, 8], [3, 3], [1, 1], [1, 1]).is_err());
    }

    #[test]
    fn repeat_runs_of_a_channel_gate() {
        assert_eq!(repeat_run(&[1, 4, 1, 1], &[1, 4, 8, 8]), Some(64));
        assert_eq!(repeat_run(&[4, 1, 1], &[1, 4, 8, 8]), Some(64));
        assert_eq!(repeat_run(&[2, 4, 1], &[2, 4, 3]), Some(3));
        // Varies along a trailing axis, or covers one element each: not a run.
        assert_eq!(repeat_run(&[1, 1, 8, 8], &[1, 4, 8, 8]), None);
        assert_eq!(repeat_run(&[1, 4, 8, 1], &[1, 4, 8, 1]), None);
        assert_eq!(repeat_run(&[1, 2, 3, 4, 5], &[2, 3, 4, 5]), None);
    }
}
