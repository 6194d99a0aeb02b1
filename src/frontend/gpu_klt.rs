//! Lucas-Kanade on the GPU (wgpu), the twin of [`super::klt`]: every tracking job of a frame
//! (both cameras) in one dispatch, the back-checks in a second, one submit and one readback. The
//! pyramids are uploaded as the CPU builds them (padded 8-bit levels); buffers grow once and are
//! then reused.

use bytemuck::{Pod, Zeroable};
use wgpu::util::DeviceExt as _;

use super::klt::KltParams;
use super::pyramid::Pyramid;
use crate::gpu::{GpuContext, GpuError};

/// One tracking request: track `p` from pyramid `src` (index into the slice given to
/// [`GpuKlt::track`]) into pyramid `dst`, starting from `guess`; with `back`, also track the
/// result back into `src` (starting at `p`) for a forward-backward check, in the same dispatch.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct KltJob {
    pub src: usize,
    pub dst: usize,
    pub p: (f32, f32),
    pub guess: (f32, f32),
    pub back: bool,
}

/// What a job gave: the forward result and, when asked, the back-tracked position.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct KltResult {
    pub fwd: Option<(f32, f32)>,
    pub back: Option<(f32, f32)>,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GpuLevel {
    offset: u32,
    w: u32,
    h: u32,
    stride: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GpuJob {
    src: u32,
    dst: u32,
    px: f32,
    py: f32,
    gx: f32,
    gy: f32,
    back: u32,
    pad: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GpuParams {
    win: u32,
    top: u32,
    max_iter: u32,
    n_jobs: u32,
    eps: f32,
    min_eig: f32,
    pad: [f32; 2],
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct GpuOut {
    x: f32,
    y: f32,
    bx: f32,
    by: f32,
    ok: u32,
    pad: [u32; 3],
}

/// A growable GPU buffer.
struct Slot {
    buf: wgpu::Buffer,
    size: u64,
}

/// The GPU tracker: pipeline and reusable buffers.
pub struct GpuKlt {
    pipeline: wgpu::ComputePipeline,
    pipeline_back: wgpu::ComputePipeline,
    bind_back: Option<wgpu::BindGroup>,
    img: Option<Slot>,
    levels: Option<Slot>,
    jobs: Option<Slot>,
    out: Option<Slot>,
    staging: Option<Slot>,
    params: wgpu::Buffer,
    bind: Option<wgpu::BindGroup>,
    // Host scratch, reused.
    bytes: Vec<u8>,
    level_info: Vec<GpuLevel>,
    job_data: Vec<GpuJob>,
}

fn ensure(
    ctx: &GpuContext,
    slot: &mut Option<Slot>,
    size: u64,
    usage: wgpu::BufferUsages,
    label: &str,
) -> bool {
    let size = size.max(16).next_multiple_of(16);
    if slot.as_ref().is_some_and(|s| s.size >= size) {
        return false;
    }
    let buf = ctx.device.create_buffer(&wgpu::BufferDescriptor {
        label: Some(label),
        size,
        usage,
        mapped_at_creation: false,
    });
    *slot = Some(Slot { buf, size });
    true
}

impl GpuKlt {
    pub fn new(ctx: &GpuContext) -> Self {
        let module = ctx
            .device
            .create_shader_module(wgpu::ShaderModuleDescriptor {
                label: Some("frontend_klt"),
                source: wgpu::ShaderSource::Wgsl(
                    include_str!("../../shaders/frontend_klt.wgsl").into(),
                ),
            });
        let make = |entry: &str| {
            ctx.device
                .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                    label: Some(entry),
                    layout: None,
                    module: &module,
                    entry_point: Some(entry),
                    compilation_options: Default::default(),
                    cache: None,
                })
        };
        let (pipeline, pipeline_back) = (make("main"), make("main_back"));
        let params = ctx
            .device
            .create_buffer_init(&wgpu::util::BufferInitDescriptor {
                label: Some("klt params"),
                contents: bytemuck::bytes_of(&GpuParams::zeroed()),
                usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            });
        GpuKlt {
            pipeline,
            pipeline_back,
            bind_back: None,
            img: None,
            levels: None,
            jobs: None,
            out: None,
            staging: None,
            params,
            bind: None,
            bytes: Vec::new(),
            level_info: Vec::new(),
            job_data: Vec::new(),
        }
    }

    /// Runs every job; `out[i]` is what `jobs[i]` gave, as [`super::klt::track`] would.
    pub fn track(
        &mut self,
        ctx: &GpuContext,
        pyramids: &[&Pyramid],
        jobs: &[KltJob],
        params: &KltParams,
        out: &mut Vec<KltResult>,
    ) -> Result<(), GpuError> {
        out.clear();
        if jobs.is_empty() {
            return Ok(());
        }
        let win = params.window.clamp(3, super::klt::MAX_WINDOW) | 1;
        let n_levels = pyramids.iter().map(|p| p.levels.len()).min().unwrap_or(1);
        let top = params.levels.min(n_levels - 1);
        // Images and level table.
        self.bytes.clear();
        self.level_info.clear();
        let mut first_level = Vec::with_capacity(pyramids.len());
        for p in pyramids {
            first_level.push(self.level_info.len() as u32);
            for l in &p.levels[..n_levels] {
                let offset = self.bytes.len() as u32;
                self.bytes.extend_from_slice(&l.img);
                while self.bytes.len() % 4 != 0 {
                    self.bytes.push(0);
                }
                self.level_info.push(GpuLevel {
                    offset,
                    w: l.w as u32,
                    h: l.h as u32,
                    stride: l.stride() as u32,
                });
            }
        }
        self.job_data.clear();
        self.job_data.extend(jobs.iter().map(|j| GpuJob {
            src: first_level[j.src],
            dst: first_level[j.dst],
            px: j.p.0,
            py: j.p.1,
            gx: j.guess.0,
            gy: j.guess.1,
            back: j.back as u32,
            pad: 0,
        }));
        let storage = wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_DST;
        let out_bytes = (jobs.len() * std::mem::size_of::<GpuOut>()) as u64;
        let mut grown = false;
        grown |= ensure(
            ctx,
            &mut self.img,
            self.bytes.len() as u64,
            storage,
            "klt images",
        );
        grown |= ensure(
            ctx,
            &mut self.levels,
            (self.level_info.len() * 16) as u64,
            storage,
            "klt levels",
        );
        grown |= ensure(
            ctx,
            &mut self.jobs,
            std::mem::size_of_val(self.job_data.as_slice()) as u64,
            storage,
            "klt jobs",
        );
        grown |= ensure(
            ctx,
            &mut self.out,
            out_bytes,
            wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC,
            "klt out",
        );
        ensure(
            ctx,
            &mut self.staging,
            out_bytes,
            wgpu::BufferUsages::MAP_READ | wgpu::BufferUsages::COPY_DST,
            "klt staging",
        );
        let (img, levels, job_buf, out_buf) = (
            &self.img.as_ref().expect("ensured").buf,
            &self.levels.as_ref().expect("ensured").buf,
            &self.jobs.as_ref().expect("ensured").buf,
            &self.out.as_ref().expect("ensured").buf,
        );
        if grown || self.bind.is_none() {
            let entries = [
                wgpu::BindGroupEntry {
                    binding: 0,
                    resource: img.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 1,
                    resource: levels.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 2,
                    resource: job_buf.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 3,
                    resource: self.params.as_entire_binding(),
                },
                wgpu::BindGroupEntry {
                    binding: 4,
                    resource: out_buf.as_entire_binding(),
                },
            ];
            // Pipelines with derived layouts need a bind group each.
            let group = |p: &wgpu::ComputePipeline| {
                ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some("klt"),
                    layout: &p.get_bind_group_layout(0),
                    entries: &entries,
                })
            };
            self.bind = Some(group(&self.pipeline));
            self.bind_back = Some(group(&self.pipeline_back));
        }
        ctx.queue.write_buffer(img, 0, &self.bytes);
        ctx.queue
            .write_buffer(levels, 0, bytemuck::cast_slice(&self.level_info));
        ctx.queue
            .write_buffer(job_buf, 0, bytemuck::cast_slice(&self.job_data));
        let gp = GpuParams {
            win: win as u32,
            top: top as u32,
            max_iter: params.max_iterations as u32,
            n_jobs: jobs.len() as u32,
            eps: params.epsilon,
            min_eig: params.min_eigen,
            pad: [0.0; 2],
        };
        ctx.queue
            .write_buffer(&self.params, 0, bytemuck::bytes_of(&gp));
        let mut enc = ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some("klt") });
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("klt"),
                timestamp_writes: None,
            });
            let groups = (jobs.len() as u32).div_ceil(64);
            pass.set_pipeline(&self.pipeline);
            pass.set_bind_group(0, self.bind.as_ref(), &[]);
            pass.dispatch_workgroups(groups, 1, 1);
            if jobs.iter().any(|j| j.back) {
                // Storage writes of one dispatch are visible to the next in the same pass.
                pass.set_pipeline(&self.pipeline_back);
                pass.set_bind_group(0, self.bind_back.as_ref(), &[]);
                pass.dispatch_workgroups(groups, 1, 1);
            }
        }
        let staging = &self.staging.as_ref().expect("ensured").buf;
        enc.copy_buffer_to_buffer(out_buf, 0, staging, 0, out_bytes);
        ctx.queue.submit([enc.finish()]);
        let slice = staging.slice(..out_bytes);
        let (tx, rx) = std::sync::mpsc::channel();
        slice.map_async(wgpu::MapMode::Read, move |r| {
            let _ = tx.send(r);
        });
        ctx.device
            .poll(wgpu::PollType::wait_indefinitely())
            .map_err(|e| GpuError::Readback(e.to_string()))?;
        rx.recv()
            .map_err(|e| GpuError::Readback(e.to_string()))?
            .map_err(|e| GpuError::Readback(e.to_string()))?;
        {
            let data = slice
                .get_mapped_range()
                .map_err(|e| GpuError::Readback(e.to_string()))?;
            let res: &[GpuOut] = bytemuck::cast_slice(&data);
            out.extend(res.iter().map(|r| KltResult {
                fwd: (r.ok & 1 != 0).then_some((r.x, r.y)),
                back: (r.ok & 2 != 0).then_some((r.bx, r.by)),
            }));
        }
        staging.unmap();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    /// The shader parses and validates on any machine, with or without a GPU.
    #[test]
    fn shader_validates() {
        let src = include_str!("../../shaders/frontend_klt.wgsl");
        let module = naga::front::wgsl::parse_str(src)
            .unwrap_or_else(|e| panic!("{}", e.emit_to_string(src)));
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::empty(),
        )
        .validate(&module)
        .expect("frontend_klt.wgsl validates");
    }
}
