//! One front-end frame on the GPU in one submit and one readback: the raw images go up once,
//! the pyramids of both cameras are built where the KLT reads them, the previous frame's left
//! pyramid is still resident for temporal tracking, corners are found on the new left image,
//! and the features just tracked are matched into the right image by chained jobs (their start
//! is the temporal result, read on the GPU). Kernel launches cost more than the work at these
//! sizes, so nothing goes back and forth between stages.
//!
//! What needs the CPU in between stays there: RANSAC and the corner selection run on the
//! readback; the few new corners' stereo matches are tracked on the CPU over the read-back
//! pyramids (bit-identical to the CPU's own), which avoids a second submit.

use std::time::{Duration, Instant};

use super::gpu_corners::{self, CornerKernel};
use super::gpu_klt::{
    GpuJob, GpuLevel, GpuOut, KltBind, KltKernel, KltResult, NO_SEED, OUT_BYTES, SCRATCH_BYTES,
};
use super::gpu_pyramid::{self, MAX_LEVELS, PyramidKernel};
use super::klt::KltParams;
use super::pyramid::Pyramid;
use crate::gpu::{GpuContext, GpuError, GrowBuffer, read_back};

/// One frame's request.
#[derive(Debug, Clone, Copy)]
pub struct GpuFrameInput<'a> {
    /// The left image, `left_size` = (w, h), row-major without padding.
    pub left: &'a [u8],
    pub left_size: (usize, usize),
    /// The right image and its size, for stereo.
    pub right: Option<(&'a [u8], (usize, usize))>,
    /// Points of the previous left image to track into this one (ignored on the first frame).
    pub track: &'a [(f32, f32)],
    /// Pyramid levels (level 0 included), 1 to 8.
    pub levels: usize,
    /// Find corners on the new left image, this far from the edge (None: skip).
    pub detect_border: Option<usize>,
    /// Copy both new pyramids back (for CPU work on them and for tests).
    pub read_pyramids: bool,
    pub klt: &'a KltParams,
    /// A stereo job starts only from a temporal result whose back-tracked point lands this close
    /// to its start, px (the tracker's forward-backward threshold).
    pub fb_threshold_px: f32,
}

/// Where one frame's time went, host side.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct GpuTiming {
    /// Staging the uploads, recording and submitting.
    pub upload: Duration,
    /// Waiting for the GPU's work and the copy into the mapped buffer.
    pub gpu: Duration,
    /// Decoding the mapped bytes into host structures.
    pub readback: Duration,
    /// Queue submits made for the frame (counted by [`GpuContext::submit`]).
    pub submits: u32,
}

/// One frame's results.
#[derive(Debug, Clone, Default)]
pub struct GpuFrameOutput {
    /// Per `track[i]`: tracked into the new left image, with its back-check.
    pub temporal: Vec<KltResult>,
    /// Per `track[i]` (stereo only): the temporal result, when its back-check passed within the
    /// threshold, tracked into the right image, with its back-check.
    pub stereo: Vec<KltResult>,
    /// 3x3 local maxima of the Shi-Tomasi response `(response, x, y)`, in no particular order.
    pub local_maxima: Vec<(f32, u32, u32)>,
    /// How many the GPU found (more than `local_maxima` holds when its list overflowed).
    pub maxima_found: usize,
    pub timing: GpuTiming,
}

/// Level table and byte layout of the resident pyramids: two left slots (this frame's and the
/// previous one, alternating) and one right.
#[derive(Debug, Clone, PartialEq)]
struct Layout {
    key: ((usize, usize), Option<(usize, usize)>, usize),
    table: Vec<GpuLevel>,
    /// Level-0 index of slot 0, slot 1 (left) and 2 (right, if any).
    first: [u32; 3],
    /// Byte range of each slot in the image buffer.
    range: [(u64, u64); 3],
    img_bytes: u64,
    levels: usize,
}

impl Layout {
    fn new(key: ((usize, usize), Option<(usize, usize)>, usize)) -> Self {
        let (left, right, levels) = key;
        let mut table = Vec::new();
        let mut offset = 0u64;
        let mut first = [0u32; 3];
        let mut range = [(0u64, 0u64); 3];
        for slot in 0..3 {
            let size = if slot < 2 { Some(left) } else { right };
            let start = offset;
            if let Some((w, h)) = size {
                let sizes = gpu_pyramid::level_sizes(w, h, levels);
                first[slot] = gpu_pyramid::plan_pyramid(&sizes, &mut offset, &mut table);
            }
            range[slot] = (start, offset - start);
        }
        Layout {
            key,
            table,
            first,
            range,
            img_bytes: offset,
            levels,
        }
    }

    /// The levels of a slot as `(w, h, bytes)` out of that slot's read-back bytes.
    fn levels_of<'a>(
        &'a self,
        slot: usize,
        bytes: &'a [u8],
    ) -> impl ExactSizeIterator<Item = (usize, usize, &'a [u8])> + 'a {
        let first = self.first[slot] as usize;
        let base = self.range[slot].0;
        self.table[first..first + self.levels].iter().map(move |l| {
            let at = (l.offset as u64 - base) as usize;
            (l.w as usize, l.h as usize, &bytes[at..])
        })
    }
}

/// The resident GPU front end.
pub struct GpuFrontend {
    klt: KltKernel,
    pyramid: PyramidKernel,
    corners: CornerKernel,
    raw: GrowBuffer,
    img: GrowBuffer,
    level_buf: GrowBuffer,
    jobs: GrowBuffer,
    out: GrowBuffer,
    scratch: GrowBuffer,
    response: GrowBuffer,
    cands: GrowBuffer,
    staging: GrowBuffer,
    klt_bind: Option<KltBind>,
    corner_bind: Option<wgpu::BindGroup>,
    layout: Option<Layout>,
    /// The left slot written last, and whether it holds a frame of the current layout.
    newest: usize,
    has_prev: bool,
    // Host scratch, reused.
    raw_bytes: Vec<u8>,
    job_data: Vec<GpuJob>,
}

/// Candidate list length for a `w x h` image: one local maximum per 8 pixels, about twice what
/// textured EuRoC frames give (17.4k of 361k pixels); a 3x3 maximum is rarer than one per 4
/// pixels except on plateaus.
fn capacity(w: usize, h: usize) -> usize {
    (w * h / 8).max(1024)
}

impl GpuFrontend {
    pub fn new(ctx: &GpuContext) -> Self {
        use wgpu::BufferUsages as U;
        let storage = U::STORAGE | U::COPY_DST;
        GpuFrontend {
            klt: KltKernel::new(ctx),
            pyramid: PyramidKernel::new(ctx),
            corners: CornerKernel::new(ctx),
            raw: GrowBuffer::new("front raw images", storage),
            img: GrowBuffer::new("front pyramids", U::STORAGE | U::COPY_SRC),
            level_buf: GrowBuffer::new("front levels", storage),
            jobs: GrowBuffer::new("front jobs", storage),
            out: GrowBuffer::new("front klt out", U::STORAGE | U::COPY_SRC),
            scratch: GrowBuffer::new("front klt scratch", U::STORAGE),
            response: GrowBuffer::new("front response", U::STORAGE),
            cands: GrowBuffer::new("front corners", U::STORAGE | U::COPY_SRC | U::COPY_DST),
            staging: GrowBuffer::new("front staging", U::MAP_READ | U::COPY_DST),
            klt_bind: None,
            corner_bind: None,
            layout: None,
            newest: 0,
            has_prev: false,
            raw_bytes: Vec::new(),
            job_data: Vec::new(),
        }
    }

    /// Forgets the resident previous frame: the next call tracks nothing.
    pub fn reset(&mut self) {
        self.has_prev = false;
    }

    /// Runs one frame: one submit, one readback. `left_pyr` and `right_pyr` receive the new
    /// pyramids when `input.read_pyramids` is set (else they are left as they were).
    pub fn frame(
        &mut self,
        ctx: &GpuContext,
        input: &GpuFrameInput<'_>,
        out: &mut GpuFrameOutput,
        left_pyr: &mut Pyramid,
        right_pyr: &mut Pyramid,
    ) -> Result<(), GpuError> {
        let t0 = Instant::now();
        let submits_before = ctx.submits();
        let (klt, fb_threshold_px) = (input.klt, input.fb_threshold_px);
        let (w, h) = input.left_size;
        check_image("left", input.left, w, h)?;
        if let Some((r, (rw, rh))) = input.right {
            check_image("right", r, rw, rh)?;
        }
        if !(1..=MAX_LEVELS).contains(&input.levels) {
            return Err(GpuError::Input(format!(
                "{} pyramid levels (1 to {MAX_LEVELS} supported)",
                input.levels
            )));
        }
        let key = (input.left_size, input.right.map(|r| r.1), input.levels);
        if self.layout.as_ref().is_none_or(|l| l.key != key) {
            self.layout = Some(Layout::new(key));
            self.has_prev = false;
        }
        let layout = self.layout.as_ref().expect("planned above");
        let stereo = input.right.is_some();
        let (prev, new) = (self.newest, 1 - self.newest);
        let n = if self.has_prev { input.track.len() } else { 0 };
        let n_jobs = n * if stereo { 2 } else { 1 };
        let cap = capacity(w, h);

        // Uploads: raw images (left, then right at a 4-byte boundary), level table, jobs.
        self.raw_bytes.clear();
        self.raw_bytes.extend_from_slice(input.left);
        let right_at = self.raw_bytes.len().next_multiple_of(4);
        self.raw_bytes.resize(right_at, 0);
        if let Some((r, _)) = input.right {
            self.raw_bytes.extend_from_slice(r);
        }
        self.raw_bytes
            .resize(self.raw_bytes.len().next_multiple_of(4), 0);
        self.job_data.clear();
        for &p in &input.track[..n] {
            self.job_data.push(GpuJob {
                src: layout.first[prev],
                dst: layout.first[new],
                px: p.0,
                py: p.1,
                gx: p.0,
                gy: p.1,
                back: 1,
                seed: NO_SEED,
            });
        }
        if stereo {
            for i in 0..n {
                self.job_data.push(GpuJob {
                    src: layout.first[new],
                    dst: layout.first[2],
                    px: 0.0,
                    py: 0.0,
                    gx: 0.0,
                    gy: 0.0,
                    back: 1,
                    seed: i as u32,
                });
            }
        }
        let out_bytes = n_jobs as u64 * OUT_BYTES;
        let cand_bytes = gpu_corners::HEADER_BYTES + cap as u64 * gpu_corners::ITEM_BYTES;
        let detect = input.detect_border.is_some();
        let mut read = out_bytes;
        let cand_at = read;
        if detect {
            read += cand_bytes;
        }
        let pyr_at = read;
        if input.read_pyramids {
            read += layout.range[new].1 + if stereo { layout.range[2].1 } else { 0 };
        }
        let mut grown = self.raw.ensure(ctx, self.raw_bytes.len() as u64);
        grown |= self.img.ensure(ctx, layout.img_bytes);
        grown |= self
            .level_buf
            .ensure(ctx, std::mem::size_of_val(layout.table.as_slice()) as u64);
        grown |= self
            .jobs
            .ensure(ctx, (n_jobs * std::mem::size_of::<GpuJob>()) as u64);
        grown |= self.out.ensure(ctx, out_bytes);
        grown |= self.scratch.ensure(ctx, n_jobs as u64 * SCRATCH_BYTES);
        grown |= self.response.ensure(ctx, (w * h * 4) as u64);
        grown |= self.cands.ensure(ctx, cand_bytes);
        self.staging.ensure(ctx, read);
        if grown || self.klt_bind.is_none() {
            self.klt_bind = Some(self.klt.bind(
                ctx,
                self.img.get(),
                self.level_buf.get(),
                self.jobs.get(),
                self.out.get(),
                self.scratch.get(),
            ));
            self.corner_bind = Some(self.corners.bind(
                ctx,
                self.img.get(),
                self.level_buf.get(),
                self.response.get(),
                self.cands.get(),
            ));
            self.pyramid
                .bind(ctx, self.raw.get(), self.img.get(), self.level_buf.get());
        }
        let q = &ctx.queue;
        q.write_buffer(self.raw.get(), 0, &self.raw_bytes);
        q.write_buffer(self.level_buf.get(), 0, bytemuck::cast_slice(&layout.table));
        if n_jobs > 0 {
            q.write_buffer(self.jobs.get(), 0, bytemuck::cast_slice(&self.job_data));
        }
        let top = klt.levels.min(input.levels - 1);
        self.klt
            .write_params(ctx, klt, top, n_jobs, fb_threshold_px);
        let firsts: &[u32] = if stereo {
            &[layout.first[new], layout.first[2]]
        } else {
            &[layout.first[new]]
        };
        self.pyramid.write_steps(
            ctx,
            &layout.table,
            firsts,
            &[0, right_at as u32],
            input.levels,
        );
        if let Some(border) = input.detect_border {
            self.corners
                .write_params(ctx, layout.first[new], border, cap as u32);
        }

        let mut enc = ctx
            .device
            .create_command_encoder(&wgpu::CommandEncoderDescriptor {
                label: Some("front frame"),
            });
        if detect {
            enc.clear_buffer(self.cands.get(), 0, Some(gpu_corners::HEADER_BYTES));
        }
        {
            let mut pass = enc.begin_compute_pass(&wgpu::ComputePassDescriptor {
                label: Some("front frame"),
                timestamp_writes: None,
            });
            self.pyramid.encode(&mut pass);
            if detect {
                let bind = self.corner_bind.as_ref().expect("bound above");
                self.corners.encode(&mut pass, bind, w, h);
            }
            let bind = self.klt_bind.as_ref().expect("bound above");
            self.klt.encode(&mut pass, bind, n_jobs, stereo);
        }
        let staging = self.staging.get();
        if out_bytes > 0 {
            enc.copy_buffer_to_buffer(self.out.get(), 0, staging, 0, out_bytes);
        }
        if detect {
            enc.copy_buffer_to_buffer(self.cands.get(), 0, staging, cand_at, cand_bytes);
        }
        if input.read_pyramids {
            let (start, len) = layout.range[new];
            enc.copy_buffer_to_buffer(self.img.get(), start, staging, pyr_at, len);
            if stereo {
                let (rs, rl) = layout.range[2];
                enc.copy_buffer_to_buffer(self.img.get(), rs, staging, pyr_at + len, rl);
            }
        }
        ctx.submit([enc.finish()]);
        let upload = t0.elapsed();

        out.temporal.clear();
        out.stereo.clear();
        out.local_maxima.clear();
        out.maxima_found = 0;
        let n_track = input.track.len();
        let ((), waited) = if read > 0 {
            read_back(ctx, staging, read, |bytes| {
                let res: &[GpuOut] = bytemuck::cast_slice(&bytes[..out_bytes as usize]);
                out.temporal.extend(res[..n].iter().map(GpuOut::result));
                if stereo {
                    out.stereo.extend(res[n..].iter().map(GpuOut::result));
                }
                if detect {
                    let c = &bytes[cand_at as usize..(cand_at + cand_bytes) as usize];
                    out.maxima_found = gpu_corners::decode(c, cap, &mut out.local_maxima);
                }
                if input.read_pyramids {
                    let len = layout.range[new].1 as usize;
                    let b = &bytes[pyr_at as usize..];
                    left_pyr.load_padded(layout.levels_of(new, &b[..len]));
                    if stereo {
                        right_pyr.load_padded(layout.levels_of(2, &b[len..]));
                    }
                }
            })?
        } else {
            ((), Duration::ZERO)
        };
        // Points that could not be tracked (first frame, new layout) get empty results.
        out.temporal.resize(n_track, KltResult::default());
        if stereo {
            out.stereo.resize(n_track, KltResult::default());
        }
        let total = t0.elapsed();
        out.timing = GpuTiming {
            upload,
            gpu: waited,
            readback: total.saturating_sub(upload + waited),
            submits: (ctx.submits() - submits_before) as u32,
        };
        self.newest = new;
        self.has_prev = true;
        Ok(())
    }
}

fn check_image(name: &str, img: &[u8], w: usize, h: usize) -> Result<(), GpuError> {
    if w == 0 || h == 0 || w > 65535 || h > 65535 {
        return Err(GpuError::Input(format!(
            "{name} image is {w}x{h} (1 to 65535 px a side)"
        )));
    }
    if img.len() != w * h {
        return Err(GpuError::Input(format!(
            "{name} image has {} bytes, {w}x{h} needs {}",
            img.len(),
            w * h
        )));
    }
    Ok(())
}
