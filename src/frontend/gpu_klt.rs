//! Lucas-Kanade on the GPU (wgpu), the twin of [`super::klt`]: the kernel that the resident
//! front end ([`super::gpu_frame`]) records into its frame's submit, every tracking job of a
//! frame (both cameras) in one dispatch and the back-checks in a second, over the padded 8-bit
//! pyramid levels the GPU built.

use bytemuck::{Pod, Zeroable};

use super::klt::KltParams;
use crate::gpu::GpuContext;

/// What a job gave: the forward result and, when asked, the back-tracked position.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct KltResult {
    pub fwd: Option<(f32, f32)>,
    pub back: Option<(f32, f32)>,
}

/// A padded pyramid level as the shaders see it (byte offset into the image buffer).
#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Debug, PartialEq)]
pub(crate) struct GpuLevel {
    pub offset: u32,
    pub w: u32,
    pub h: u32,
    pub stride: u32,
}

/// No seed: the job starts at its own point.
pub(crate) const NO_SEED: u32 = u32::MAX;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
pub(crate) struct GpuJob {
    pub src: u32,
    pub dst: u32,
    pub px: f32,
    pub py: f32,
    pub gx: f32,
    pub gy: f32,
    pub back: u32,
    /// [`NO_SEED`], or the job whose back-checked forward result is this job's start (and guess).
    pub seed: u32,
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
    fb2: f32,
    chained: u32,
}

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
pub(crate) struct GpuOut {
    x: f32,
    y: f32,
    bx: f32,
    by: f32,
    ok: u32,
    pad: [u32; 3],
}

impl GpuOut {
    pub(crate) fn result(&self) -> KltResult {
        KltResult {
            fwd: (self.ok & 1 != 0).then_some((self.x, self.y)),
            back: (self.ok & 2 != 0).then_some((self.bx, self.by)),
        }
    }
}

/// Template scratch per job, bytes (the shader's `SCRATCH` floats).
pub(crate) const SCRATCH_BYTES: u64 = 3972 * 4;

/// Bytes per result in the output buffer.
pub(crate) const OUT_BYTES: u64 = std::mem::size_of::<GpuOut>() as u64;

/// Uniform slots are this far apart (WebGPU's minimum uniform offset alignment).
const PARAMS_STRIDE: u64 = 256;

/// The KLT shader's pipelines with one explicit bind-group layout (images, level table, jobs,
/// parameters, results). The parameters have two slots, plain and chained phase, each with its
/// bind group.
pub(crate) struct KltKernel {
    layout: wgpu::BindGroupLayout,
    forward: wgpu::ComputePipeline,
    back: wgpu::ComputePipeline,
    params: wgpu::Buffer,
}

/// Bind groups of the two phases.
pub(crate) struct KltBind([wgpu::BindGroup; 2]);

/// Bind-group layout entries for compute buffers: `(binding, kind)`.
pub(crate) fn layout_entries(kinds: &[wgpu::BufferBindingType]) -> Vec<wgpu::BindGroupLayoutEntry> {
    kinds
        .iter()
        .enumerate()
        .map(|(i, &ty)| wgpu::BindGroupLayoutEntry {
            binding: i as u32,
            visibility: wgpu::ShaderStages::COMPUTE,
            ty: wgpu::BindingType::Buffer {
                ty,
                has_dynamic_offset: false,
                min_binding_size: None,
            },
            count: None,
        })
        .collect()
}

/// Compute pipelines for `entries` of one WGSL module, all with `layout`.
pub(crate) fn pipelines<const N: usize>(
    ctx: &GpuContext,
    label: &str,
    source: &'static str,
    layout: &wgpu::BindGroupLayout,
    entries: [&str; N],
) -> [wgpu::ComputePipeline; N] {
    let module = ctx
        .device
        .create_shader_module(wgpu::ShaderModuleDescriptor {
            label: Some(label),
            source: wgpu::ShaderSource::Wgsl(source.into()),
        });
    let pl = ctx
        .device
        .create_pipeline_layout(&wgpu::PipelineLayoutDescriptor {
            label: Some(label),
            bind_group_layouts: &[Some(layout)],
            immediate_size: 0,
        });
    entries.map(|entry| {
        ctx.device
            .create_compute_pipeline(&wgpu::ComputePipelineDescriptor {
                label: Some(entry),
                layout: Some(&pl),
                module: &module,
                entry_point: Some(entry),
                compilation_options: Default::default(),
                cache: None,
            })
    })
}

/// A bind group over whole buffers, in binding order.
pub(crate) fn bind_group(
    ctx: &GpuContext,
    label: &str,
    layout: &wgpu::BindGroupLayout,
    buffers: &[wgpu::BindingResource<'_>],
) -> wgpu::BindGroup {
    let entries: Vec<_> = buffers
        .iter()
        .enumerate()
        .map(|(i, r)| wgpu::BindGroupEntry {
            binding: i as u32,
            resource: r.clone(),
        })
        .collect();
    ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
        label: Some(label),
        layout,
        entries: &entries,
    })
}

impl KltKernel {
    pub(crate) fn new(ctx: &GpuContext) -> Self {
        use wgpu::BufferBindingType as B;
        let ro = B::Storage { read_only: true };
        let layout = ctx
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("klt"),
                entries: &layout_entries(&[
                    ro,
                    ro,
                    ro,
                    B::Uniform,
                    B::Storage { read_only: false },
                    B::Storage { read_only: false },
                ]),
            });
        let [forward, back] = pipelines(
            ctx,
            "frontend_klt",
            include_str!("../../shaders/frontend_klt.wgsl"),
            &layout,
            ["main", "main_back"],
        );
        let params = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("klt params"),
            size: 2 * PARAMS_STRIDE,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        KltKernel {
            layout,
            forward,
            back,
            params,
        }
    }

    /// The bind group for these buffers.
    pub(crate) fn bind(
        &self,
        ctx: &GpuContext,
        img: &wgpu::Buffer,
        levels: &wgpu::Buffer,
        jobs: &wgpu::Buffer,
        out: &wgpu::Buffer,
        scratch: &wgpu::Buffer,
    ) -> KltBind {
        KltBind([0, 1].map(|k| {
            bind_group(
                ctx,
                "klt",
                &self.layout,
                &[
                    img.as_entire_binding(),
                    levels.as_entire_binding(),
                    jobs.as_entire_binding(),
                    wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                        buffer: &self.params,
                        offset: k * PARAMS_STRIDE,
                        size: wgpu::BufferSize::new(std::mem::size_of::<GpuParams>() as u64),
                    }),
                    out.as_entire_binding(),
                    scratch.as_entire_binding(),
                ],
            )
        }))
    }

    /// Queues the parameters for the next submit; `fb_threshold_px` gates chained jobs' seeds.
    pub(crate) fn write_params(
        &self,
        ctx: &GpuContext,
        params: &KltParams,
        top: usize,
        n_jobs: usize,
        fb_threshold_px: f32,
    ) {
        let win = params.window.clamp(3, super::klt::MAX_WINDOW) | 1;
        let mut bytes = [0u8; 2 * PARAMS_STRIDE as usize];
        for chained in 0..2 {
            let gp = GpuParams {
                win: win as u32,
                top: top as u32,
                max_iter: params.max_iterations as u32,
                n_jobs: n_jobs as u32,
                eps: params.epsilon,
                min_eig: params.min_eigen,
                fb2: fb_threshold_px * fb_threshold_px,
                chained,
            };
            let at = chained as usize * PARAMS_STRIDE as usize;
            bytes[at..at + std::mem::size_of::<GpuParams>()]
                .copy_from_slice(bytemuck::bytes_of(&gp));
        }
        ctx.queue.write_buffer(&self.params, 0, &bytes);
    }

    /// Records the dispatches: plain jobs forward and their back-checks, then chained jobs
    /// (and theirs). Storage writes of one dispatch are visible to the next in the same pass.
    pub(crate) fn encode(
        &self,
        pass: &mut wgpu::ComputePass<'_>,
        bind: &KltBind,
        n_jobs: usize,
        chained: bool,
    ) {
        if n_jobs == 0 {
            return;
        }
        let groups = (n_jobs as u32).div_ceil(64);
        for phase in 0..1 + chained as usize {
            pass.set_bind_group(0, &bind.0[phase], &[]);
            pass.set_pipeline(&self.forward);
            pass.dispatch_workgroups(groups, 1, 1);
            pass.set_pipeline(&self.back);
            pass.dispatch_workgroups(groups, 1, 1);
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    /// Parses and validates a shader with naga (no GPU needed).
    pub(crate) fn validate(name: &str, src: &str) {
        let module = naga::front::wgsl::parse_str(src)
            .unwrap_or_else(|e| panic!("{name}: {}", e.emit_to_string(src)));
        naga::valid::Validator::new(
            naga::valid::ValidationFlags::all(),
            naga::valid::Capabilities::empty(),
        )
        .validate(&module)
        .unwrap_or_else(|e| panic!("{name} does not validate: {e:?}"));
    }

    /// The shader parses and validates on any machine, with or without a GPU.
    #[test]
    fn shader_validates() {
        validate(
            "frontend_klt.wgsl",
            include_str!("../../shaders/frontend_klt.wgsl"),
        );
    }
}
