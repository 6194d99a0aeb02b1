//! Shi-Tomasi response and 3x3 non-maximum suppression on the GPU
//! (`shaders/frontend_corners.wgsl`), the twins of the first half of
//! [`super::shi_tomasi::Detector::detect`]. The GPU appends the local maxima to a list; the CPU
//! then applies the quality threshold, the mask around tracked features and the grid-balanced
//! selection to that list ([`super::shi_tomasi::Detector::select_from`]), which is short
//! compared with the image.

use bytemuck::{Pod, Zeroable};

use super::gpu_klt::{bind_group, layout_entries, pipelines};
use crate::gpu::GpuContext;

/// Header bytes of the candidate buffer (the atomic count, padded).
pub(crate) const HEADER_BYTES: u64 = 16;
/// Bytes per candidate.
pub(crate) const ITEM_BYTES: u64 = 8;

#[repr(C)]
#[derive(Clone, Copy, Pod, Zeroable)]
struct CornerParams {
    level: u32,
    border: u32,
    capacity: u32,
    floor: f32,
}

/// The response and NMS pipelines.
pub(crate) struct CornerKernel {
    layout: wgpu::BindGroupLayout,
    response: wgpu::ComputePipeline,
    nms: wgpu::ComputePipeline,
    params: wgpu::Buffer,
}

impl CornerKernel {
    pub(crate) fn new(ctx: &GpuContext) -> Self {
        use wgpu::BufferBindingType as B;
        let (ro, rw) = (
            B::Storage { read_only: true },
            B::Storage { read_only: false },
        );
        let layout = ctx
            .device
            .create_bind_group_layout(&wgpu::BindGroupLayoutDescriptor {
                label: Some("corners"),
                entries: &layout_entries(&[ro, ro, B::Uniform, rw, rw]),
            });
        let [response, nms] = pipelines(
            ctx,
            "frontend_corners",
            include_str!("../../shaders/frontend_corners.wgsl"),
            &layout,
            ["main_response", "main_nms"],
        );
        let params = ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some("corner params"),
            size: std::mem::size_of::<CornerParams>() as u64,
            usage: wgpu::BufferUsages::UNIFORM | wgpu::BufferUsages::COPY_DST,
            mapped_at_creation: false,
        });
        CornerKernel {
            layout,
            response,
            nms,
            params,
        }
    }

    pub(crate) fn bind(
        &self,
        ctx: &GpuContext,
        img: &wgpu::Buffer,
        levels: &wgpu::Buffer,
        response: &wgpu::Buffer,
        cands: &wgpu::Buffer,
    ) -> wgpu::BindGroup {
        bind_group(
            ctx,
            "corners",
            &self.layout,
            &[
                img.as_entire_binding(),
                levels.as_entire_binding(),
                self.params.as_entire_binding(),
                response.as_entire_binding(),
                cands.as_entire_binding(),
            ],
        )
    }

    /// Queues the parameters: corners of level `level` (index into the level table), at least
    /// `border` px from the edge, at most `capacity` of them kept.
    pub(crate) fn write_params(&self, ctx: &GpuContext, level: u32, border: usize, capacity: u32) {
        let p = CornerParams {
            level,
            border: border.max(2) as u32,
            capacity,
            floor: 0.0,
        };
        ctx.queue
            .write_buffer(&self.params, 0, bytemuck::bytes_of(&p));
    }

    /// Records the response and NMS dispatches over a `w x h` level. The candidate count must
    /// have been cleared earlier in the same submit.
    pub(crate) fn encode(
        &self,
        pass: &mut wgpu::ComputePass<'_>,
        bind: &wgpu::BindGroup,
        w: usize,
        h: usize,
    ) {
        let (gx, gy) = ((w as u32).div_ceil(8), (h as u32).div_ceil(8));
        pass.set_bind_group(0, bind, &[]);
        pass.set_pipeline(&self.response);
        pass.dispatch_workgroups(gx, gy, 1);
        pass.set_pipeline(&self.nms);
        pass.dispatch_workgroups(gx, gy, 1);
    }
}

/// Decodes the read-back candidate buffer into `(response, x, y)`; returns how many the GPU
/// found (more than it kept when the list overflowed).
pub(crate) fn decode(bytes: &[u8], capacity: usize, out: &mut Vec<(f32, u32, u32)>) -> usize {
    out.clear();
    let header: &[u32] = bytemuck::cast_slice(&bytes[..HEADER_BYTES as usize]);
    let found = header[0] as usize;
    let items: &[[u32; 2]] = bytemuck::cast_slice(&bytes[HEADER_BYTES as usize..]);
    out.extend(
        items[..found.min(capacity).min(items.len())]
            .iter()
            .map(|&[xy, v]| (f32::from_bits(v), xy & 0xffff, xy >> 16)),
    );
    found
}

#[cfg(test)]
mod tests {
    #[test]
    fn shader_validates() {
        super::super::gpu_klt::tests::validate(
            "frontend_corners.wgsl",
            include_str!("../../shaders/frontend_corners.wgsl"),
        );
    }
}
