//! Activation fusion: a Conv and the activation that alone reads it become one step.

use std::collections::HashMap;

use crate::detector::activation::Act;
use crate::detector::ir::{Bcast, BinKind, Op, Step, ValueId};

/// Folds Conv + activation into the Conv: Sigmoid then Mul by the Conv output (SiLU), Relu or
/// Sigmoid alone. Only when the Conv output has no other reader and is not a graph output.
/// Returns how many activations were fused.
pub(super) fn fuse_activations(steps: &mut Vec<Step>, keep: &[ValueId]) -> usize {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detector::plan::test_graph::{node, plan, pointwise_conv, step};

    fn conv(inputs: &[usize], outputs: &[usize]) -> Step {
        step(
            "conv",
            Op::Conv(Box::new(pointwise_conv(2))),
            inputs,
            outputs,
        )
    }

    fn mul(inputs: &[usize], outputs: &[usize]) -> Step {
        let op = Op::Binary {
            kind: BinKind::Mul,
            bcast: Bcast::Same,
        };
        step("mul", op, inputs, outputs)
    }

    fn act_of(s: &Step) -> Act {
        match &s.op {
            Op::Conv(p) => p.act,
            other => panic!("not a conv: {other:?}"),
        }
    }

    #[test]
    fn sigmoid_times_input_becomes_silu() {
        // 0 -conv-> 1 -sigmoid-> 2; mul(1, 2) -> 3 (either operand order).
        for order in [[1, 2], [2, 1]] {
            let mut steps = vec![
                conv(&[0], &[1]),
                step("sig", Op::Act(Act::Sigmoid), &[1], &[2]),
                mul(&order, &[3]),
            ];
            assert_eq!(fuse_activations(&mut steps, &[3]), 1);
            assert_eq!(steps.len(), 1);
            assert_eq!(act_of(&steps[0]), Act::Silu);
            assert_eq!(steps[0].outputs, [3]);
            assert_eq!(steps[0].name, "conv");
        }
    }

    #[test]
    fn a_lone_activation_fuses() {
        for act in [Act::Relu, Act::Sigmoid, Act::HardSwish] {
            let mut steps = vec![conv(&[0], &[1]), step("a", Op::Act(act), &[1], &[2])];
            assert_eq!(fuse_activations(&mut steps, &[2]), 1);
            assert_eq!(steps.len(), 1);
            assert_eq!(act_of(&steps[0]), act);
            assert_eq!(steps[0].outputs, [2]);
        }
    }

    #[test]
    fn a_conv_output_read_elsewhere_or_kept_is_not_fused() {
        // Graph output: the pre-activation value must survive.
        let mut steps = vec![conv(&[0], &[1]), step("a", Op::Act(Act::Relu), &[1], &[2])];
        assert_eq!(fuse_activations(&mut steps, &[1, 2]), 0);
        assert_eq!(steps.len(), 2);
        // A second reader (the concat) needs the pre-activation value too.
        let mut steps = vec![
            conv(&[0], &[1]),
            step("a", Op::Act(Act::Relu), &[1], &[2]),
            step("cat", Op::Concat { axis: 1 }, &[1, 2], &[3]),
        ];
        assert_eq!(fuse_activations(&mut steps, &[3]), 0);
        assert_eq!(act_of(&steps[0]), Act::None);
        // Sigmoid whose output is also read by someone else: not a SiLU.
        let mut steps = vec![
            conv(&[0], &[1]),
            step("sig", Op::Act(Act::Sigmoid), &[1], &[2]),
            mul(&[1, 2], &[3]),
            step("cat", Op::Concat { axis: 1 }, &[2, 3], &[4]),
        ];
        assert_eq!(fuse_activations(&mut steps, &[4]), 0);
        assert_eq!(steps.len(), 4);
    }

    #[test]
    fn a_broadcast_mul_is_not_silu() {
        let mut steps = vec![
            conv(&[0], &[1]),
            step("sig", Op::Act(Act::Sigmoid), &[1], &[2]),
            step(
                "mul",
                Op::Binary {
                    kind: BinKind::Mul,
                    bcast: Bcast::ScalarB,
                },
                &[1, 2],
                &[3],
            ),
        ];
        assert_eq!(fuse_activations(&mut steps, &[3]), 0);
        assert_eq!(steps.len(), 3);
    }

    #[test]
    fn planned_conv_silu_is_one_step() {
        use crate::detector::plan::test_graph::f32_tensor;
        let nodes = vec![
            node("c", "Conv", &["x", "w"], &["y"], vec![]),
            node("s", "Sigmoid", &["y"], &["g"], vec![]),
            node("m", "Mul", &["y", "g"], &["z"], vec![]),
        ];
        let w = f32_tensor("w", &[2, 2, 1, 1], &[1.0, 0.0, 0.0, 1.0]);
        let p = plan(nodes, vec![w], &[1, 2, 3, 3], &["z"]).unwrap();
        assert_eq!(p.steps.len(), 1);
        assert_eq!(p.steps[0].op.kind(), "Conv+silu");
        assert_eq!(p.stats.fused_activations, 1);
    }
}
