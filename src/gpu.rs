//! One wgpu device for every GPU stage (front end now, detector later), and the rules for when
//! there is none: the caller gets a typed error and decides whether to fall back or fail.

use std::sync::atomic::{AtomicU64, Ordering};

/// Why no GPU is available.
#[derive(Debug, Clone, thiserror::Error)]
pub enum GpuError {
    #[error(
        "no GPU adapter found ({0}); set WGPU_BACKEND=vulkan and install a Vulkan driver (e.g. mesa-vulkan-drivers for lavapipe)"
    )]
    NoAdapter(String),
    #[error("the GPU adapter {adapter} refused a device: {msg}")]
    Device { adapter: String, msg: String },
    #[error("GPU readback failed: {0}")]
    Readback(String),
    #[error("GPU stage refused its input: {0}")]
    Input(String),
}

/// A device and its queue, and how many submits went to the queue.
///
/// Every submit goes through [`GpuContext::submit`] (clippy.toml disallows
/// `wgpu::Queue::submit` elsewhere), so stages can report the submits a frame really took.
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
    submits: AtomicU64,
}

impl GpuContext {
    /// Opens the preferred adapter (`WGPU_BACKEND`, `WGPU_ADAPTER_NAME` and friends are honoured).
    pub fn new() -> Result<Self, GpuError> {
        let instance =
            wgpu::Instance::new(wgpu::InstanceDescriptor::new_without_display_handle_from_env());
        let adapter = pollster::block_on(instance.request_adapter(&wgpu::RequestAdapterOptions {
            power_preference: wgpu::PowerPreference::HighPerformance,
            ..Default::default()
        }))
        .map_err(|e| GpuError::NoAdapter(e.to_string()))?;
        let info = adapter.get_info();
        let (device, queue) = pollster::block_on(adapter.request_device(&wgpu::DeviceDescriptor {
            label: Some("rpeod"),
            required_limits: adapter.limits(),
            ..Default::default()
        }))
        .map_err(|e| GpuError::Device {
            adapter: info.name.clone(),
            msg: e.to_string(),
        })?;
        Ok(GpuContext {
            device,
            queue,
            info,
            submits: AtomicU64::new(0),
        })
    }

    /// Submits `commands` to the queue and counts the submit.
    pub fn submit<I>(&self, commands: I) -> wgpu::SubmissionIndex
    where
        I: IntoIterator<Item = wgpu::CommandBuffer>,
    {
        self.submits.fetch_add(1, Ordering::Relaxed);
        #[allow(clippy::disallowed_methods)] // the one counted submit
        self.queue.submit(commands)
    }

    /// Submits made through this context so far.
    pub fn submits(&self) -> u64 {
        self.submits.load(Ordering::Relaxed)
    }
}

/// A GPU buffer that grows to the largest size asked for and is then reused, so a stage
/// allocates on its first frames only.
pub(crate) struct GrowBuffer {
    buf: Option<wgpu::Buffer>,
    size: u64,
    usage: wgpu::BufferUsages,
    label: &'static str,
}

impl GrowBuffer {
    pub(crate) fn new(label: &'static str, usage: wgpu::BufferUsages) -> Self {
        GrowBuffer {
            buf: None,
            size: 0,
            usage,
            label,
        }
    }

    /// Makes the buffer hold at least `size` bytes; true when it was (re)allocated, so bind
    /// groups that name it must be rebuilt.
    pub(crate) fn ensure(&mut self, ctx: &GpuContext, size: u64) -> bool {
        let size = size.max(16).next_multiple_of(16);
        if self.buf.is_some() && self.size >= size {
            return false;
        }
        self.buf = Some(ctx.device.create_buffer(&wgpu::BufferDescriptor {
            label: Some(self.label),
            size,
            usage: self.usage,
            mapped_at_creation: false,
        }));
        self.size = size;
        true
    }

    /// The buffer; [`GrowBuffer::ensure`] must have run.
    pub(crate) fn get(&self) -> &wgpu::Buffer {
        self.buf.as_ref().expect("GrowBuffer::ensure runs first")
    }
}

/// Maps the first `size` bytes of `staging` (a MAP_READ buffer whose copy was just submitted),
/// waits for them, hands them to `f` and unmaps. Also returns how long the wait took (the GPU's
/// work and the copy), so callers can split their time.
pub(crate) fn read_back<R>(
    ctx: &GpuContext,
    staging: &wgpu::Buffer,
    size: u64,
    f: impl FnOnce(&[u8]) -> R,
) -> Result<(R, std::time::Duration), GpuError> {
    let start = std::time::Instant::now();
    let slice = staging.slice(..size);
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
    let waited = start.elapsed();
    let r = {
        let data = slice
            .get_mapped_range()
            .map_err(|e| GpuError::Readback(e.to_string()))?;
        f(&data)
    };
    staging.unmap();
    Ok((r, waited))
}
