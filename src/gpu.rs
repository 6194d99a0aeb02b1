//! One wgpu device for every GPU stage (front end now, detector later), and the rules for when
//! there is none: the caller gets a typed error and decides whether to fall back or fail.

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
}

/// A device and its queue.
pub struct GpuContext {
    pub device: wgpu::Device,
    pub queue: wgpu::Queue,
    pub info: wgpu::AdapterInfo,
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
        })
    }
}
