//! Buffer assignment: runtime values share engine buffers when their lifetimes do not overlap.

use crate::detector::ir::{Op, Slot, Step, Value, ValueId};

/// Liveness-based buffer sharing: a value takes the smallest free buffer that fits (or grows
/// the largest free one); a buffer returns to the pool after the last step that reads it.
pub(super) fn assign_buffers(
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

#[cfg(test)]
mod tests {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    use super::*;
    use crate::detector::activation::Act;
    use crate::detector::ir::{Bcast, BinKind};
    use crate::detector::plan::test_graph::step;

    fn values(lens: &[usize]) -> Vec<Value> {
        lens.iter()
            .enumerate()
            .map(|(i, &n)| Value {
                name: format!("v{i}"),
                shape: vec![n],
                init: None,
            })
            .collect()
    }

    /// Panics when two values whose lifetimes overlap share a buffer, or a buffer is too small.
    /// A value lives from the step that writes it (the input: before the first) to the last step
    /// that reads it (kept values and the input: forever). The one sharing allowed is a `Copy`
    /// whose source dies at that step handing its buffer to its output.
    fn check_no_live_aliasing(
        values: &[Value],
        steps: &[Step],
        input: ValueId,
        keep: &[ValueId],
        slots: &[Slot],
        lens: &[usize],
    ) {
        let n = values.len();
        let mut def = vec![None::<usize>; n];
        let mut last = vec![None::<usize>; n];
        def[input] = Some(0);
        for (i, s) in steps.iter().enumerate() {
            for &v in &s.inputs {
                last[v] = Some(i + 1);
            }
            for &o in &s.outputs {
                def[o] = Some(i + 1);
            }
        }
        for &k in keep.iter().chain([&input]) {
            last[k] = Some(usize::MAX);
        }
        let span = |v: usize| {
            let d = def[v].expect("a buffer for a value nobody writes");
            (d, last[v].unwrap_or(d))
        };
        let handover = |a: usize, b: usize| {
            steps.iter().enumerate().any(|(i, s)| {
                matches!(s.op, Op::Copy)
                    && s.inputs == [a]
                    && s.outputs == [b]
                    && last[a] == Some(i + 1)
            })
        };
        for a in 0..n {
            let Slot::Buf(ba) = slots[a] else { continue };
            assert!(
                lens[ba] >= values[a].len(),
                "buffer {ba} too small for v{a}"
            );
            for (b, _) in slots
                .iter()
                .enumerate()
                .skip(a + 1)
                .filter(|(_, s)| **s == Slot::Buf(ba))
            {
                let ((da, la), (db, lb)) = (span(a), span(b));
                let overlap = da <= lb && db <= la;
                assert!(
                    !overlap || handover(a, b) || handover(b, a),
                    "v{a} [{da}, {la}] and v{b} [{db}, {lb}] share buffer {ba}"
                );
            }
        }
    }

    #[test]
    fn a_chain_reuses_two_buffers_and_keeps_the_input() {
        // x(0) -> relu 1 -> relu 2 -> relu 3 -> relu 4 (output).
        let vals = values(&[8, 8, 8, 8, 8]);
        let steps: Vec<Step> = (0..4)
            .map(|i| step("r", Op::Act(Act::Relu), &[i], &[i + 1]))
            .collect();
        let (slots, lens) = assign_buffers(&vals, &steps, 0, &[4]);
        check_no_live_aliasing(&vals, &steps, 0, &[4], &slots, &lens);
        // The input keeps its own buffer; the intermediates ping-pong between two.
        assert_eq!(lens.len(), 3, "{slots:?}");
        assert!((1..5).all(|v| slots[v] != slots[0]));
    }

    #[test]
    fn a_reshape_takes_over_a_dying_input_but_not_a_live_one() {
        let add = || Op::Binary {
            kind: BinKind::Add,
            bcast: Bcast::Same,
        };
        // 0 -relu-> 1 -copy-> 2 -relu-> 3: value 1 dies at the copy, which reuses its buffer.
        let vals = values(&[6, 6, 6, 6, 6]);
        let mut steps = vec![
            step("a", Op::Act(Act::Relu), &[0], &[1]),
            step("reshape", Op::Copy, &[1], &[2]),
            step("b", Op::Act(Act::Relu), &[2], &[3]),
        ];
        let (slots, lens) = assign_buffers(&vals, &steps, 0, &[3]);
        check_no_live_aliasing(&vals, &steps, 0, &[3], &slots, &lens);
        assert_eq!(slots[1], slots[2]);
        // Value 1 is also read after the copy: the copy's output needs a buffer of its own.
        steps.push(step("add", add(), &[1, 3], &[4]));
        let (slots, lens) = assign_buffers(&vals, &steps, 0, &[4]);
        check_no_live_aliasing(&vals, &steps, 0, &[4], &slots, &lens);
        assert_ne!(slots[1], slots[2]);
    }

    #[test]
    fn constants_and_dead_values_get_no_buffer() {
        let mut vals = values(&[4, 4, 4, 4]);
        vals[1].init = Some(vec![1.0; 4]);
        let add = Op::Binary {
            kind: BinKind::Add,
            bcast: Bcast::Same,
        };
        let steps = vec![step("add", add, &[0, 1], &[2])];
        let (slots, lens) = assign_buffers(&vals, &steps, 0, &[2]);
        check_no_live_aliasing(&vals, &steps, 0, &[2], &slots, &lens);
        assert_eq!(slots[1], Slot::Const);
        assert_eq!(slots[3], Slot::Unused);
        assert_ne!(slots[0], slots[2]);
    }

    #[test]
    fn random_graphs_never_alias_live_values() {
        let mut rng = ChaCha8Rng::seed_from_u64(15);
        for _ in 0..200 {
            let mut lens = vec![rng.random_range(1..64)];
            let mut steps = Vec::new();
            let n_steps = rng.random_range(1..20);
            for _ in 0..n_steps {
                let v = lens.len();
                let a = rng.random_range(0..v);
                let b = rng.random_range(0..v);
                let kind = rng.random_range(0..4);
                let (op, ins, outs) = match kind {
                    0 => (Op::Act(Act::Relu), vec![a], vec![v]),
                    1 => (Op::Copy, vec![a], vec![v]),
                    2 => (
                        Op::Binary {
                            kind: BinKind::Add,
                            bcast: Bcast::Same,
                        },
                        vec![a, b],
                        vec![v],
                    ),
                    _ => (Op::Split { axis: 0 }, vec![a], vec![v, v + 1]),
                };
                for _ in &outs {
                    lens.push(if matches!(op, Op::Copy) {
                        lens[a]
                    } else {
                        rng.random_range(1..64)
                    });
                }
                steps.push(step("s", op, &ins, &outs));
            }
            let vals = values(&lens);
            let keep = [lens.len() - 1];
            let (slots, blens) = assign_buffers(&vals, &steps, 0, &keep);
            check_no_live_aliasing(&vals, &steps, 0, &keep, &slots, &blens);
        }
    }
}
