//! The GPU twin of [`super::Engine`]: the same [`Plan`] run with wgpu compute shaders
//! (`shaders/detector.wgsl`).
//!
//! Everything is created once in [`GpuEngine::new`]: one storage buffer per planned buffer (the
//! CPU plan's liveness sharing carries over), the weights, constants and index tables uploaded,
//! one uniform block and bind group per step. [`GpuEngine::run`] then writes the input, records
//! every step as a dispatch into one compute pass of one command buffer, submits it once and
//! reads the outputs back. Kernels are direct (one invocation per output element) and follow
//! the CPU kernels' arithmetic, so the parity test can hold them to the CPU engine.

use wgpu::util::DeviceExt as _;

use super::DetectorError;
use super::activation::Act;
use super::ir::{Bcast, BinKind, Op, Slot, ValueId};
use super::plan::Plan;
use crate::gpu::{GpuContext, GpuError};

/// Elements per workgroup (`@workgroup_size(64)` in the shader).
const WG: u32 = 64;
/// Most workgroups per dispatch dimension (WebGPU's default limit).
const MAX_GROUPS: u32 = 65_535;

/// Matches `Params` in the shader: 24 `u32` then 4 `f32`.
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    u: [u32; 24],
    f: [f32; 4],
}

/// A buffer a dispatch binds: an activation buffer or one of the engine's own.
enum Res {
    Act(usize),
    Own(usize),
}

/// One dispatch before recording: entry point, parameters, element count, bindings.
type Job = (&'static str, Params, usize, Vec<(u32, Res)>);

/// A recorded dispatch.
struct Dispatch {
    pipeline: usize,
    bind: wgpu::BindGroup,
    groups: (u32, u32),
}

/// A planned model on the GPU.
pub struct GpuEngine {
    plan: Plan,
    pipelines: Vec<wgpu::ComputePipeline>,
    buffers: Vec<wgpu::Buffer>,
    dispatches: Vec<Dispatch>,
    /// Where each output lives: (buffer, length), and its staging buffer.
    readback: Vec<(wgpu::Buffer, u64)>,
    outputs: Vec<Vec<f32>>,
    /// Keeps weights, constants, index tables and uniforms alive (the bind groups use them).
    _owned: Vec<wgpu::Buffer>,
}

const ENTRIES: [&str; 10] = [
    "conv",
    "activation",
    "binary",
    "binary_index",
    "maxpool",
    "global_avg_pool",
    "concat_part",
    "split_part",
    "resize_nearest",
    "gather",
];

fn pipe(name: &str) -> usize {
    ENTRIES
        .iter()
        .position(|e| *e == name)
        .expect("known entry")
}

fn act_code(a: Act) -> (u32, [f32; 2]) {
    match a {
        Act::None => (0, [0.0; 2]),
        Act::Relu => (1, [0.0; 2]),
        Act::Sigmoid => (2, [0.0; 2]),
        Act::Silu => (3, [0.0; 2]),
        Act::HardSwish => (4, [0.0; 2]),
        Act::HardSigmoid { alpha, beta } => (5, [alpha, beta]),
    }
}

fn groups_for(total: usize) -> Result<(u32, u32), DetectorError> {
    let g = u32::try_from(total.div_ceil(WG as usize))
        .ok()
        .filter(|&g| g <= MAX_GROUPS * MAX_GROUPS)
        .ok_or_else(|| {
            DetectorError::Model(format!("{total} elements are too many for one dispatch"))
        })?;
    let gx = g.clamp(1, MAX_GROUPS);
    Ok((gx, g.div_ceil(gx).max(1)))
}

fn u32s(v: &[usize]) -> Result<Vec<u32>, DetectorError> {
    v.iter()
        .map(|&x| {
            u32::try_from(x).map_err(|_| {
                DetectorError::Model(format!("{x} does not fit the GPU's 32-bit indices"))
            })
        })
        .collect()
}

impl GpuEngine {
    /// Uploads `plan` to the device of `ctx`.
    pub fn new(ctx: &GpuContext, plan: Plan) -> Result<GpuEngine, DetectorError> {
        let dev = &ctx.device;
        let module = dev.create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some("detector"),
            source: wgpu::ShaderSource::Wgsl(include_str!("../../shaders/detector.wgsl").into()),
        });
        let pipelines: Vec<wgpu::ComputePipeline> = ENTRIES
            .iter()
            .map(|e| {
                dev.create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(e),
                    layout: None,
                    module: &module,
                    entry_point: Some(e),
                    compilation_options: Default::default(),
                    cache: None,
                })
            })
            .collect();
        let limit = dev.limits().max_storage_buffer_binding_size as usize;
        let storage = wgpu::BufferUsages::STORAGE
            | wgpu::BufferUsages::COPY_DST
            | wgpu::BufferUsages::COPY_SRC;
        let mut buffers = Vec::new();
        for (i, &len) in plan.buffer_lens.iter().enumerate() {
            let bytes = len.max(1) * 4;
            if bytes > limit {
                return Err(DetectorError::Model(format!(
                    "buffer {i} needs {bytes} bytes, above the device's storage binding limit {limit}"
                )));
            }
            buffers.push(dev.create_buffer(&wgpu::BufferDescriptor {
                label: Some("detector activations"),
                size: bytes as u64,
                usage: storage,
                mapped_at_creation: false,
            }));
        }
        let mut owned: Vec<wgpu::Buffer> = Vec::new();
        let upload = |owned: &mut Vec<wgpu::Buffer>, bytes: &[u8], usage: wgpu::BufferUsages| {
            let pad = [0u8; 4];
            let contents = if bytes.is_empty() { &pad[..] } else { bytes };
            owned.push(dev.create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("detector constant"),
                contents,
                usage,
            }));
            owned.len() - 1
        };
        let read_only = wgpu::BufferUsages::STORAGE;
        // Constants a step reads (grids, anchors, scalars) become buffers of their own.
        let mut const_buf: Vec<Option<usize>> = vec![None; plan.values.len()];
        for (v, val) in plan.values.iter().enumerate() {
            if plan.slots[v] == Slot::Const {
                let data = val.init.as_deref().unwrap_or(&[]);
                const_buf[v] = Some(upload(&mut owned, bytemuck::cast_slice(data), read_only));
            }
        }
        let value_res = |v: ValueId| -> Option<Res> {
            match plan.slots[v] {
                Slot::Buf(b) => Some(Res::Act(b)),
                Slot::Const => const_buf[v].map(Res::Own),
                Slot::Unused => None,
            }
        };
        let mut dispatches = Vec::new();
        for step in &plan.steps {
            let shape = |v: ValueId| plan.values[v].shape.clone();
            let len = |v: ValueId| plan.values[v].len();
            let missing =
                || DetectorError::Model(format!("step `{}`: a value has no buffer", step.name));
            // (entry, params, binding -> resource) per dispatch of this step.
            let mut jobs: Vec<Job> = Vec::new();
            let params = |u: &[usize], f: [f32; 4]| -> Result<Params, DetectorError> {
                let mut p = Params { u: [0; 24], f };
                p.u[..u.len()].copy_from_slice(&u32s(u)?);
                Ok(p)
            };
            let out0 = step.outputs[0];
            match &step.op {
                Op::Conv(c) => {
                    let (code, ab) = act_code(c.act);
                    let total = len(out0);
                    let w = upload(&mut owned, bytemuck::cast_slice(&c.weight), read_only);
                    let bias = upload(&mut owned, bytemuck::cast_slice(&c.bias), read_only);
                    let p = params(
                        &[
                            total,
                            c.cin,
                            c.h,
                            c.w,
                            c.cout,
                            c.oh,
                            c.ow,
                            c.kh,
                            c.kw,
                            c.sh,
                            c.sw,
                            c.ph,
                            c.pw,
                            c.dh,
                            c.dw,
                            c.group,
                            code as usize,
                        ],
                        [ab[0], ab[1], 0.0, 0.0],
                    )?;
                    let x = value_res(step.inputs[0]).ok_or_else(missing)?;
                    let y = value_res(out0).ok_or_else(missing)?;
                    jobs.push((
                        "conv",
                        p,
                        total,
                        vec![(1, x), (2, y), (3, Res::Own(w)), (4, Res::Own(bias))],
                    ));
                }
                Op::Act(a) => {
                    let (code, ab) = act_code(*a);
                    let total = len(out0);
                    let p = params(&[total, code as usize], [ab[0], ab[1], 0.0, 0.0])?;
                    let x = value_res(step.inputs[0]).ok_or_else(missing)?;
                    let y = value_res(out0).ok_or_else(missing)?;
                    jobs.push(("activation", p, total, vec![(1, x), (2, y)]));
                }
                Op::Binary { kind, bcast } => {
                    let k = match kind {
                        BinKind::Add => 0,
                        BinKind::Sub => 1,
                        BinKind::Mul => 2,
                        BinKind::Div => 3,
                        BinKind::Pow => 4,
                    };
                    let total = len(out0);
                    let a = value_res(step.inputs[0]).ok_or_else(missing)?;
                    let b = value_res(step.inputs[1]).ok_or_else(missing)?;
                    let y = value_res(out0).ok_or_else(missing)?;
                    let (mode, inner) = match bcast {
                        Bcast::Same => (0, 0),
                        Bcast::ScalarA => (1, 0),
                        Bcast::ScalarB => (2, 0),
                        Bcast::RepeatB(n) => (3, *n),
                        Bcast::RepeatA(n) => (4, *n),
                        Bcast::Index(..) => (5, 0),
                    };
                    if let Bcast::Index(ia, ib) = bcast {
                        let mut both = ia.clone();
                        both.extend_from_slice(ib);
                        let t = upload(&mut owned, bytemuck::cast_slice(&both), read_only);
                        let p = params(&[total, k], [0.0; 4])?;
                        jobs.push((
                            "binary_index",
                            p,
                            total,
                            vec![(1, a), (2, y), (3, b), (5, Res::Own(t))],
                        ));
                    } else {
                        let p = params(&[total, k, mode, inner], [0.0; 4])?;
                        jobs.push(("binary", p, total, vec![(1, a), (2, y), (3, b)]));
                    }
                }
                Op::MaxPool(pp) => {
                    let (s, o) = (shape(step.inputs[0]), shape(out0));
                    let total = len(out0);
                    let p = params(
                        &[
                            total, s[2], s[3], o[2], o[3], pp.kh, pp.kw, pp.sh, pp.sw, pp.ph, pp.pw,
                        ],
                        [0.0; 4],
                    )?;
                    let x = value_res(step.inputs[0]).ok_or_else(missing)?;
                    let y = value_res(out0).ok_or_else(missing)?;
                    jobs.push(("maxpool", p, total, vec![(1, x), (2, y)]));
                }
                Op::GlobalAvgPool => {
                    let s = shape(step.inputs[0]);
                    let total = len(out0);
                    let p = params(&[total, s[2..].iter().product()], [0.0; 4])?;
                    let x = value_res(step.inputs[0]).ok_or_else(missing)?;
                    let y = value_res(out0).ok_or_else(missing)?;
                    jobs.push(("global_avg_pool", p, total, vec![(1, x), (2, y)]));
                }
                Op::ResizeNearest { rows, cols } => {
                    let (s, o) = (shape(step.inputs[0]), shape(out0));
                    let r = s.len();
                    let total = len(out0);
                    let mut t = rows.clone();
                    t.extend_from_slice(cols);
                    let t = upload(&mut owned, bytemuck::cast_slice(&t), read_only);
                    let p = params(&[total, s[r - 2], s[r - 1], o[r - 2], o[r - 1]], [0.0; 4])?;
                    let x = value_res(step.inputs[0]).ok_or_else(missing)?;
                    let y = value_res(out0).ok_or_else(missing)?;
                    jobs.push((
                        "resize_nearest",
                        p,
                        total,
                        vec![(1, x), (2, y), (5, Res::Own(t))],
                    ));
                }
                Op::Concat { axis } => {
                    let o = shape(out0);
                    let out_inner: usize = o[*axis..].iter().product();
                    let stride: usize = o[*axis + 1..].iter().product();
                    let mut off = 0;
                    for &v in &step.inputs {
                        let s = shape(v);
                        let total = len(v);
                        let inner: usize = s[*axis..].iter().product();
                        let p = params(&[total, inner, out_inner, off * stride], [0.0; 4])?;
                        let x = value_res(v).ok_or_else(missing)?;
                        let y = value_res(out0).ok_or_else(missing)?;
                        jobs.push(("concat_part", p, total, vec![(1, x), (2, y)]));
                        off += s[*axis];
                    }
                }
                Op::Split { axis } => {
                    let s = shape(step.inputs[0]);
                    let in_inner: usize = s[*axis..].iter().product();
                    let stride: usize = s[*axis + 1..].iter().product();
                    let mut off = 0;
                    for &o in &step.outputs {
                        let os = shape(o);
                        let total = len(o);
                        if let Some(y) = value_res(o) {
                            let inner: usize = os[*axis..].iter().product();
                            let p = params(&[total, inner, in_inner, off * stride], [0.0; 4])?;
                            let x = value_res(step.inputs[0]).ok_or_else(missing)?;
                            jobs.push(("split_part", p, total, vec![(1, x), (2, y)]));
                        }
                        off += os[*axis];
                    }
                }
                Op::Transpose { perm, .. } => {
                    let (_, index) = super::tensor::transpose_index(&shape(step.inputs[0]), perm);
                    let t = upload(&mut owned, bytemuck::cast_slice(&u32s(&index)?), read_only);
                    let total = len(out0);
                    let p = params(&[total], [0.0; 4])?;
                    let x = value_res(step.inputs[0]).ok_or_else(missing)?;
                    let y = value_res(out0).ok_or_else(missing)?;
                    jobs.push(("gather", p, total, vec![(1, x), (2, y), (5, Res::Own(t))]));
                }
                Op::Gather { index } => {
                    let t = upload(&mut owned, bytemuck::cast_slice(index), read_only);
                    let total = len(out0);
                    let p = params(&[total], [0.0; 4])?;
                    let x = value_res(step.inputs[0]).ok_or_else(missing)?;
                    let y = value_res(out0).ok_or_else(missing)?;
                    jobs.push(("gather", p, total, vec![(1, x), (2, y), (5, Res::Own(t))]));
                }
                Op::Copy => {
                    let (xs, ys) = (plan.slots[step.inputs[0]], plan.slots[out0]);
                    if xs == ys && matches!(xs, Slot::Buf(_)) {
                        continue; // aliased by the planner
                    }
                    let total = len(out0);
                    let p = params(&[total, total, total, 0], [0.0; 4])?;
                    let x = value_res(step.inputs[0]).ok_or_else(missing)?;
                    let Some(y) = value_res(out0) else { continue };
                    jobs.push(("concat_part", p, total, vec![(1, x), (2, y)]));
                }
            }
            for (entry, p, total, binds) in jobs {
                if total == 0 {
                    continue;
                }
                let u = upload(
                    &mut owned,
                    bytemuck::bytes_of(&p),
                    wgpu::BufferUsages::UNIFORM,
                );
                let pi = pipe(entry);
                let mut entries = vec![wgpu::BindGroupEntry {
                    binding: 0,
                    resource: owned[u].as_entire_binding(),
                }];
                for (binding, r) in &binds {
                    let buf = match r {
                        Res::Act(b) => &buffers[*b],
                        Res::Own(o) => &owned[*o],
                    };
                    entries.push(wgpu::BindGroupEntry {
                        binding: *binding,
                        resource: buf.as_entire_binding(),
                    });
                }
                let bind = dev.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some(entry),
                    layout: &pipelines[pi].get_bind_group_layout(0),
                    entries: &entries,
                });
                dispatches.push(Dispatch {
                    pipeline: pi,
                    bind,
                    groups: groups_for(total)?,
                });
            }
        }
        let mut readback = Vec::new();
        for &(_, id) in &plan.outputs {
            let bytes = (plan.values[id].len().max(1) * 4) as u64;
            readback.push((
                dev.create_buffer(&wgpu::BufferDescriptor {
                    label: Some("detector readback"),
                    size: bytes,
                    usage: wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
                    mapped_at_creation: false,
                }),
                bytes,
            ));
        }
        let outputs = plan
            .outputs
            .iter()
            .map(|&(_, id)| vec![0.0; plan.values[id].len()])
            .collect();
        Ok(GpuEngine {
            plan,
            pipelines,
            buffers,
            dispatches,
            readback,
            outputs,
            _owned: owned,
        })
    }

    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// Runs the model on `input` (NCHW, the plan's input length): one command buffer, one
    /// submit, then every output read back.
    pub fn run(&mut self, ctx: &GpuContext, input: &[f32]) -> Result<(), DetectorError> {
        let want = self.plan.values[self.plan.input].len();
        if input.len() != want {
            return Err(DetectorError::Model(format!(
                "input has {} values, the plan needs {want}",
                input.len()
            )));
        }
        if let Slot::Buf(b) = self.plan.slots[self.plan.input] {
            ctx.queue
                .write_buffer(&self.buffers[b], 0, bytemuck::cast_slice(input));
        }
        let mut enc = ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("detector"),
            });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("detector"),
                timestamp_writes: None,
            });
            for d in &self.dispatches {
                pass.set_pipeline(&self.pipelines[d.pipeline]);
                pass.set_bind_group(0, &d.bind, &[]);
                pass.dispatch_workgroups(d.groups.0, d.groups.1, 1);
            }
        }
        for (i, &(_, id)) in self.plan.outputs.iter().enumerate() {
            if let Slot::Buf(b) = self.plan.slots[id] {
                let (staging, bytes) = &self.readback[i];
                let n = (self.plan.values[id].len() * 4) as u64;
                enc.copy_buffer_to_buffer(&self.buffers[b], 0, staging, 0, n.min(*bytes));
            }
        }
        ctx.submit([enc.finish()]);
        let readback_err = |e: String| DetectorError::Gpu(GpuError::Readback(e));
        for (i, (staging, _)) in self.readback.iter().enumerate() {
            let n = self.outputs[i].len();
            if n == 0 {
                continue;
            }
            let slice = staging.slice(..(n * 4) as u64);
            let (tx, rx) = std::sync::mpsc::channel();
            slice.map_async(wgpu::MapMode::Read, move |r| {
                let _ = tx.send(r);
            });
            ctx.device
                .poll(wgpu::PollType::wait_indefinitely())
                .map_err(|e| readback_err(e.to_string()))?;
            rx.recv()
                .map_err(|e| readback_err(e.to_string()))?
                .map_err(|e| readback_err(e.to_string()))?;
            {
                let data = slice
                    .get_mapped_range()
                    .map_err(|e| readback_err(e.to_string()))?;
                self.outputs[i].copy_from_slice(bytemuck::cast_slice(&data));
            }
            staging.unmap();
        }
        Ok(())
    }

    /// Output `i` (model order) of the last run, with its shape.
    pub fn output(&self, i: usize) -> Option<(&[f32], &[usize])> {
        let &(_, id) = self.plan.outputs.get(i)?;
        Some((self.outputs.get(i)?.as_slice(), &self.plan.values[id].shape))
    }
}

#[cfg(test)]
mod tests {
    /// The shader parses and validates on any machine, with or without a GPU.
    #[test]
    fn shader_validates() {
        let src = include_str!("../../shaders/detector.wgsl");
        let module = naga::front::wgsl::parse_str(src)
            .unwrap_or_else(|e| panic!("{}", e.emit_to_string(src)));
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::empty(),
        )
        .validate(&module)
        .expect("detector.wgsl validates");
    }
}
