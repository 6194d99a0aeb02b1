//! Running a [`Plan`]: buffers allocated once, kernels called in order on a private rayon pool.
//!
//! The engine owns one `Vec<f32>` per planned buffer and the im2col scratch; a run takes each
//! step's output buffers out of the table (a pointer swap), lets the kernel write them while it
//! reads the inputs, and puts them back. Nothing is allocated after construction.

use std::path::Path;

use super::DetectorError;
use super::ir::{Op, Slot, Step, ValueId};
use super::kernels;
use super::onnx::load_model;
use super::plan::{Plan, PlanOptions};

/// Most floats all buffers of one engine may hold (16 GiB): far above any detector's activations,
/// far below what a corrupt shape asks for.
pub const MAX_FLOATS: usize = 1 << 32;

/// A planned model ready to run.
pub struct Engine {
    plan: Plan,
    buffers: Vec<Vec<f32>>,
    scratch: Vec<f32>,
    pool: rayon::ThreadPool,
    threads: usize,
}

impl Engine {
    /// Loads and plans an ONNX file; `threads` 0 means all cores.
    pub fn from_file(
        path: &Path,
        opts: &PlanOptions,
        threads: usize,
    ) -> Result<Engine, DetectorError> {
        let model = load_model(path)?;
        let plan = Plan::new(&model, opts).map_err(|e| match e {
            DetectorError::Io { .. } | DetectorError::Onnx { .. } => e,
            other => DetectorError::Onnx {
                path: path.display().to_string(),
                reason: other.to_string(),
            },
        })?;
        Engine::new(plan, threads).map_err(|e| match e {
            DetectorError::Model(reason) => DetectorError::Onnx {
                path: path.display().to_string(),
                reason,
            },
            other => other,
        })
    }

    /// Allocates the plan's buffers and a pool of `threads` workers (0: all cores).
    pub fn new(plan: Plan, threads: usize) -> Result<Engine, DetectorError> {
        let threads = if threads == 0 {
            std::thread::available_parallelism().map_or(1, |n| n.get())
        } else {
            threads
        };
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("rpeod-det-{i}"))
            .build()
            .map_err(|e| DetectorError::Model(format!("cannot start {threads} threads: {e}")))?;
        // A corrupt shape can plan to petabytes; refuse that instead of aborting on allocation.
        let floats = plan
            .buffer_lens
            .iter()
            .try_fold(0usize, |sum, &n| sum.checked_add(n))
            .and_then(|sum| sum.checked_add(plan.scratch_len.checked_mul(threads)?));
        if floats.is_none_or(|n| n > MAX_FLOATS) {
            return Err(DetectorError::Model(format!(
                "the plan needs {} floats of buffers, more than the {MAX_FLOATS} allowed (a wrong shape?)",
                floats.map_or("too many".to_string(), |n| n.to_string())
            )));
        }
        let buffers = plan.buffer_lens.iter().map(|&n| vec![0.0; n]).collect();
        let scratch = vec![0.0; plan.scratch_len * threads];
        Ok(Engine {
            plan,
            buffers,
            scratch,
            pool,
            threads,
        })
    }

    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    pub fn threads(&self) -> usize {
        self.threads
    }

    pub fn input_shape(&self) -> &[usize] {
        self.plan.input_shape()
    }

    /// The input tensor to fill before [`Engine::run`] (NCHW, row-major).
    pub fn input_mut(&mut self) -> &mut [f32] {
        let n = self.plan.values[self.plan.input].len();
        match self.plan.slots[self.plan.input] {
            Slot::Buf(b) => &mut self.buffers[b][..n],
            _ => &mut [],
        }
    }

    /// Output `i` (model order) of the last run, with its shape.
    pub fn output(&self, i: usize) -> Option<(&[f32], &[usize])> {
        let &(_, id) = self.plan.outputs.get(i)?;
        Some((self.data(id), &self.plan.values[id].shape))
    }

    fn data(&self, id: ValueId) -> &[f32] {
        let v = &self.plan.values[id];
        match self.plan.slots[id] {
            Slot::Buf(b) => &self.buffers[b][..v.len()],
            Slot::Const => v.init.as_deref().unwrap_or(&[]),
            Slot::Unused => &[],
        }
    }

    /// Runs every step and adds each step's wall time (seconds) to `times[step]`.
    pub fn run_timed(&mut self, times: &mut [f64]) {
        let threads = self.threads;
        let Engine {
            plan,
            buffers,
            scratch,
            pool,
            ..
        } = self;
        pool.install(|| {
            for (i, step) in plan.steps.iter().enumerate() {
                let t = std::time::Instant::now();
                run_step(plan, step, buffers, scratch, threads);
                if let Some(slot) = times.get_mut(i) {
                    *slot += t.elapsed().as_secs_f64();
                }
            }
        });
    }

    /// Runs every step on the current input.
    pub fn run(&mut self) {
        let threads = self.threads;
        let Engine {
            plan,
            buffers,
            scratch,
            pool,
            ..
        } = self;
        pool.install(|| {
            for step in &plan.steps {
                run_step(plan, step, buffers, scratch, threads);
            }
        });
    }
}

fn run_step(
    plan: &Plan,
    step: &Step,
    buffers: &mut [Vec<f32>],
    scratch: &mut [f32],
    threads: usize,
) {
    let slot = |id: ValueId| match plan.slots[id] {
        Slot::Buf(b) => Some(b),
        _ => None,
    };
    if let Op::Split { axis } = step.op {
        let mut offset = 0;
        for &o in &step.outputs {
            let k = plan.values[o].shape[axis];
            if let Some(b) = slot(o) {
                let mut y = std::mem::take(&mut buffers[b]);
                let x = value(plan, buffers, step.inputs[0]);
                kernels::split_part(
                    x,
                    &plan.values[step.inputs[0]].shape,
                    axis,
                    offset,
                    k,
                    &mut y[..plan.values[o].len()],
                    threads,
                );
                buffers[b] = y;
            }
            offset += k;
        }
        return;
    }
    let out0 = step.outputs[0];
    let Some(ob) = slot(out0) else { return };
    if matches!(step.op, Op::Copy) && slot(step.inputs[0]) == Some(ob) {
        return; // the planner aliased the reshape's output to its input
    }
    // Move the output buffer out (no copy) so the inputs can be borrowed beside it.
    let mut ybuf = std::mem::take(&mut buffers[ob]);
    {
        let bufs: &[Vec<f32>] = buffers;
        let input = |i: usize| value(plan, bufs, step.inputs[i]);
        let shape = |i: usize| plan.values[step.inputs[i]].shape.as_slice();
        let y = &mut ybuf[..plan.values[out0].len()];
        match &step.op {
            Op::Conv(p) => kernels::conv(p, input(0), y, scratch, threads),
            Op::Act(a) => kernels::activation(*a, input(0), y, threads),
            Op::Binary { kind, bcast } => {
                kernels::binary(*kind, bcast, input(0), input(1), y, threads)
            }
            Op::MaxPool(p) => {
                let s = shape(0);
                let o = &plan.values[out0].shape;
                kernels::maxpool(p, input(0), (s[2], s[3]), y, (o[2], o[3]), threads)
            }
            Op::GlobalAvgPool => {
                let s = shape(0);
                kernels::global_avg_pool(input(0), s[2..].iter().product(), y)
            }
            Op::ResizeNearest { rows, cols } => {
                let s = shape(0);
                let r = s.len();
                kernels::resize_nearest(input(0), (s[r - 2], s[r - 1]), y, rows, cols)
            }
            Op::Concat { axis } => {
                let out_shape = &plan.values[out0].shape;
                let mut offset = 0;
                for i in 0..step.inputs.len() {
                    kernels::concat_part(input(i), shape(i), *axis, out_shape, offset, y, threads);
                    offset += shape(i)[*axis];
                }
            }
            Op::Transpose {
                batched: Some(b), ..
            } => kernels::transpose_2d(input(0), *b, y, threads),
            Op::Transpose { perm, .. } => kernels::transpose(input(0), shape(0), perm, y),
            Op::Gather { index } => kernels::gather(input(0), index, y),
            Op::Copy => y.copy_from_slice(input(0)),
            Op::Split { .. } => {}
        }
    }
    buffers[ob] = ybuf;
}

/// The data of value `id` (a buffer prefix or a constant).
fn value<'a>(plan: &'a Plan, buffers: &'a [Vec<f32>], id: ValueId) -> &'a [f32] {
    let v = &plan.values[id];
    match plan.slots[id] {
        Slot::Buf(b) => &buffers[b][..v.len()],
        _ => v.init.as_deref().unwrap_or(&[]),
    }
}
