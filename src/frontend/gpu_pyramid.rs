//! Pyramid construction on the GPU (`shaders/frontend_pyramid.wgsl`), the twin of
//! [`super::pyramid`]: level 0 from the raw upload with its replicated border, then each level
//! from the one below, for both cameras in one dispatch per level. Integer arithmetic makes every
//! level bit-identical to the CPU's, so the KLT and corner kernels read exactly what the CPU
//! path would.

use bytemuck::{Pod, Zeroable};

use super::gpu_klt::{GpuLevel, bind_group, layout_entries, pipelines};
use super::pyramid::PAD;
use crate::gpu::GpuContext;

/// Most levels a pyramid may have here (one uniform slot per level).
pub(crate) const MAX_LEVELS: usize = 8;
/// Uniform slots are this far apart (WebGPU's minimum uniform offset alignment).
const STEP_STRIDE: u64 = 256;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable, Default)]
struct GpuStep {
    dst: [u32; 2],
    src: [u32; 2],
    raw: [u32; 2],
    words: [u32; 2],
    from_raw: u32,
    n_cams: u32,
    pad: [u32; 2],
}

/// Sizes of the levels of a `w x h` pyramid, as [`super::pyramid::Pyramid::build`] makes them.
pub(crate) fn level_sizes(w: usize, h: usize, n_levels: usize) -> Vec<(usize, usize)> {
    let mut sizes = vec![(w, h)];
    while sizes.len() < n_levels.max(1) {
        let &(pw, ph) = sizes.last().expect("non-empty");
        sizes.push((pw.div_ceil(2), ph.div_ceil(2)));
    }
    sizes
}

/// Appends the level table entries of one padded pyramid whose first byte is at `*offset`
/// (advanced past it, 4-byte aligned) and returns the index of its level 0.
pub(crate) fn plan_pyramid(
    sizes: &[(usize, usize)],
    offset: &mut u64,
    table: &mut Vec<GpuLevel>,
) -> u32 {
    let first = table.len() as u32;
    for &(w, h) in sizes {
        let bytes = ((w + 2 * PAD) * (h + 2 * PAD)) as u64;
        table.push(GpuLevel {
            offset: *offset as u32,
            w: w as u32,
            h: h as u32,
            stride: (w + 2 * PAD) as u32,
        });
        *offset += bytes.next_multiple_of(4);
    }
    first
}

/// Bytes of a level in the image buffer (4-byte aligned).
pub(crate) fn level_bytes(l: &GpuLevel) -> u64 {
    (l.stride as u64 * (l.h as u64 + 2 * PAD as u64)).next_multiple_of(4)
}

/// The pyramid pipeline, its per-level uniforms and their bind groups.
pub(crate) struct PyramidKernel {
    layout: wgpu::BindGroupLayout,
    pipeline: wgpu::ComputePipeline,
    steps: wgpu::Buffer,
    binds: Vec<wgpu::BindGroup>,
    /// Words per dispatch, per level.
    words: Vec<u32>,
}

impl PyramidKernel {
    pub(crate) fn new(ctx: &GpuContext) -> Self {
        use wgpu::BufferBindingType as B;
        let layout = ctx
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("pyramid"),
                entries: &layout_entries(&[
                    B::Storage { read_only: true },
                    B::Storage { read_only: false },
                    B::Storage { read_only: true },
                    B::Uniform,
                ]),
            });
        let [pipeline] = pipelines(
            ctx,
            "frontend_pyramid",
            include_str!("../../shaders/frontend_pyramid.wgsl"),
            &layout,
            ["main"],
        );
        let steps = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("pyramid steps"),
            size: STEP_STRIDE * MAX_LEVELS as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        PyramidKernel {
            layout,
            pipeline,
            steps,
            binds: Vec::new(),
            words: Vec::new(),
        }
    }

    /// Builds the bind groups for these buffers (after any of them was reallocated).
    pub(crate) fn bind(
        &mut self,
        ctx: &GpuContext,
        raw: &wgpu::Buffer,
        img: &wgpu::Buffer,
        levels: &wgpu::Buffer,
    ) {
        self.binds = (0..MAX_LEVELS as u64)
            .map(|k| {
                bind_group(
                    ctx,
                    "pyramid",
                    &self.layout,
                    &[
                        raw.as_entire_binding(),
                        img.as_entire_binding(),
                        levels.as_entire_binding(),
                        wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                            buffer: &self.steps,
                            offset: k * STEP_STRIDE,
                            size: wgpu::BufferSize::new(std::mem::size_of::<GpuStep>() as u64),
                        }),
                    ],
                )
            })
            .collect();
    }

    /// Queues the steps that rebuild the pyramids whose level 0 is at `first[cam]` in `table`
    /// (one per camera, at most two, `n_levels` each) from the raw images at byte offsets `raw`.
    pub(crate) fn write_steps(
        &mut self,
        ctx: &GpuContext,
        table: &[GpuLevel],
        first: &[u32],
        raw: &[u32],
        n_levels: usize,
    ) {
        assert!(!first.is_empty() && first.len() <= 2 && n_levels <= MAX_LEVELS);
        let mut bytes = vec![0u8; STEP_STRIDE as usize * n_levels];
        self.words.clear();
        for k in 0..n_levels {
            let mut s = GpuStep {
                from_raw: (k == 0) as u32,
                n_cams: first.len() as u32,
                ..Default::default()
            };
            for (c, &f) in first.iter().enumerate() {
                let dst = f + k as u32;
                s.dst[c] = dst;
                s.src[c] = if k == 0 { dst } else { dst - 1 };
                s.raw[c] = raw[c];
                s.words[c] = (level_bytes(&table[dst as usize]) / 4) as u32;
            }
            self.words.push(s.words[0] + s.words[1]);
            let at = k * STEP_STRIDE as usize;
            bytes[at..at + std::mem::size_of::<GpuStep>()].copy_from_slice(bytemuck::bytes_of(&s));
        }
        ctx.queue.write_buffer(&self.steps, 0, &bytes);
    }

    /// Records one dispatch per level written by [`PyramidKernel::write_steps`].
    pub(crate) fn encode(&self, pass: &mut wgpu::ComputePass<'_>) {
        pass.set_pipeline(&self.pipeline);
        for (bind, &words) in self.binds.iter().zip(&self.words) {
            let groups = words.div_ceil(64);
            let (x, y) = (groups.min(65535), groups.div_ceil(65535));
            pass.set_bind_group(0, bind, &[]);
            pass.dispatch_workgroups(x, y, 1);
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn shader_validates() {
        super::super::gpu_klt::tests::validate(
            "frontend_pyramid.wgsl",
            include_str!("../../shaders/frontend_pyramid.wgsl"),
        );
    }

    #[test]
    fn sizes_match_the_cpu_pyramid() {
        let mut p = super::super::pyramid::Pyramid::default();
        p.build(&vec![0u8; 37 * 20], 37, 20, 4);
        let cpu: Vec<_> = p.levels.iter().map(|l| (l.w, l.h)).collect();
        assert_eq!(super::level_sizes(37, 20, 4), cpu);
    }
}
