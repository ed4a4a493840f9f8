//! The Vulkan context: loader, instance, device selection, the compute queue, command
//! recording and submission, device buffers (with staged upload and download), compute kernels
//! (pipeline + push-descriptor set layout + push constants) and a timestamp timing helper.
//!
//! Everything unsafe in the backend lives in this file, in small functions with `SAFETY:`
//! comments. Submissions are synchronous ([`VulkanContext::run`] waits on a fence), so between
//! two runs the host may read and write any buffer.
//!
//! Memory: [`gpu_allocator`] (its `vulkan` feature only) sub-allocates device memory. Buffers live
//! in device-local memory; when that memory is also host-visible (lavapipe, integrated GPUs,
//! resizable BAR) uploads and downloads copy through the mapping, otherwise through a staging
//! buffer and a transfer command.

use std::fmt;
use std::mem::ManuallyDrop;
use std::str::FromStr;
use std::sync::{Arc, Mutex};
use std::time::Instant;

use ash::vk;
use gpu_allocator::vulkan::{
    Allocation, AllocationCreateDesc, AllocationScheme, Allocator, AllocatorCreateDesc,
};
use gpu_allocator::MemoryLocation;

use super::VulkanError;

/// Kind of physical device, in order of preference for automatic selection.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum DeviceKind {
    Discrete,
    Integrated,
    Virtual,
    Cpu,
    Other,
}

impl DeviceKind {
    /// Whether `--backend auto` counts the device as a GPU: discrete, integrated or virtual.
    /// A CPU device (lavapipe, SwiftShader) or one of unknown kind is not.
    pub fn is_gpu(self) -> bool {
        matches!(self, Self::Discrete | Self::Integrated | Self::Virtual)
    }

    fn from_vk(t: vk::PhysicalDeviceType) -> Self {
        match t {
            vk::PhysicalDeviceType::DISCRETE_GPU => Self::Discrete,
            vk::PhysicalDeviceType::INTEGRATED_GPU => Self::Integrated,
            vk::PhysicalDeviceType::VIRTUAL_GPU => Self::Virtual,
            vk::PhysicalDeviceType::CPU => Self::Cpu,
            _ => Self::Other,
        }
    }
}

impl fmt::Display for DeviceKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Discrete => "discrete GPU",
            Self::Integrated => "integrated GPU",
            Self::Virtual => "virtual GPU",
            Self::Cpu => "CPU (software)",
            Self::Other => "other",
        })
    }
}

/// What the backend knows about one physical device.
#[derive(Clone, Debug, PartialEq)]
pub struct DeviceInfo {
    /// Position in the loader's enumeration (what `--device N` selects).
    pub index: usize,
    pub name: String,
    pub kind: DeviceKind,
    /// The driver, `<name> <info>` of `VkPhysicalDeviceDriverProperties` (lavapipe:
    /// `llvmpipe Mesa 22.3.6 (LLVM 15.0.6)`; NVIDIA: `NVIDIA 535.183.01`); empty when the
    /// device predates Vulkan 1.2 and does not report it.
    pub driver: String,
    /// Vulkan API version `(major, minor, patch)` the device supports.
    pub api_version: (u32, u32, u32),
    /// Default subgroup size (lavapipe: 8 on AVX2).
    pub subgroup_size: u32,
    /// Workgroup (shared) memory per workgroup, bytes.
    pub max_shared_memory: u32,
    /// Largest storage-buffer binding, bytes.
    pub max_storage_buffer_range: u32,
    /// `None` when the backend can use the device, else why not.
    pub unsuitable: Option<String>,
}

impl fmt::Display for DeviceInfo {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let (a, b, c) = self.api_version;
        write!(
            f,
            "[{}] {} ({}, {}Vulkan {a}.{b}.{c}, subgroup {}, {} KiB shared, {} MiB max storage buffer)",
            self.index,
            self.name,
            self.kind,
            if self.driver.is_empty() { String::new() } else { format!("driver {}, ", self.driver) },
            self.subgroup_size,
            self.max_shared_memory / 1024,
            self.max_storage_buffer_range / (1024 * 1024)
        )?;
        if let Some(why) = &self.unsuitable {
            write!(f, " — unusable: {why}")?;
        }
        Ok(())
    }
}

/// Which device to use: `auto` (prefer discrete > integrated > virtual > CPU), an index into
/// [`devices`], or a case-insensitive substring of the device name. Parses from the `--device`
/// option's text: digits are an index, `auto` or empty is automatic, anything else a name.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub enum DeviceSelector {
    #[default]
    Auto,
    Index(usize),
    Name(String),
}

impl FromStr for DeviceSelector {
    type Err = std::convert::Infallible;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let s = s.trim();
        Ok(if s.is_empty() || s.eq_ignore_ascii_case("auto") {
            Self::Auto
        } else if let Ok(i) = s.parse::<usize>() {
            Self::Index(i)
        } else {
            Self::Name(s.to_string())
        })
    }
}

impl fmt::Display for DeviceSelector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Auto => f.write_str("auto"),
            Self::Index(i) => write!(f, "{i}"),
            Self::Name(n) => write!(f, "{n:?}"),
        }
    }
}

/// Picks a device from `list` (pure function of the list, tested without a GPU).
pub fn select_device(list: &[DeviceInfo], sel: &DeviceSelector) -> Result<usize, VulkanError> {
    let available = || list.iter().map(|d| d.to_string()).collect::<Vec<_>>().join("; ");
    if list.is_empty() {
        return Err(VulkanError::NoDevice);
    }
    let check = |d: &DeviceInfo| match &d.unsuitable {
        None => Ok(d.index),
        Some(why) => Err(VulkanError::Unsuitable { name: d.name.clone(), why: why.clone() }),
    };
    match sel {
        DeviceSelector::Auto => list
            .iter()
            .filter(|d| d.unsuitable.is_none())
            .min_by_key(|d| (d.kind, d.index))
            .map(|d| d.index)
            .ok_or_else(|| VulkanError::NoSuitableDevice { available: available() }),
        DeviceSelector::Index(i) => match list.iter().find(|d| d.index == *i) {
            Some(d) => check(d),
            None => Err(VulkanError::DeviceNotFound { selector: sel.to_string(), available: available() }),
        },
        DeviceSelector::Name(n) => {
            let needle = n.to_lowercase();
            let mut hits = list.iter().filter(|d| d.name.to_lowercase().contains(&needle));
            match hits.next() {
                Some(d) => check(d),
                None => {
                    Err(VulkanError::DeviceNotFound { selector: sel.to_string(), available: available() })
                }
            }
        }
    }
}

/// The device `--backend auto` trains on, from `list` (pure function of the list, tested
/// without a GPU): with `sel` [`DeviceSelector::Auto`] the usable GPU [`select_device`] prefers
/// (discrete > integrated > virtual), `None` when there is none — a CPU device such as lavapipe
/// counts as no GPU, so auto then trains on the CPU backend. An explicit `sel` must name a
/// usable GPU: a CPU device is an error saying to ask for `--backend vulkan`.
pub fn select_gpu(list: &[DeviceInfo], sel: &DeviceSelector) -> Result<Option<usize>, VulkanError> {
    match sel {
        DeviceSelector::Auto => Ok(list
            .iter()
            .filter(|d| d.unsuitable.is_none() && d.kind.is_gpu())
            .min_by_key(|d| (d.kind, d.index))
            .map(|d| d.index)),
        _ => {
            let i = select_device(list, sel)?;
            let d = list.iter().find(|d| d.index == i).ok_or(VulkanError::NoDevice)?;
            if d.kind.is_gpu() {
                Ok(Some(i))
            } else {
                Err(VulkanError::NotAGpu { name: d.name.clone(), kind: d.kind.to_string() })
            }
        }
    }
}

/// The environment variable that arms fault injection in every [`VulkanContext`] the process
/// opens, for tests of what happens when a device is lost (`device_lost_after_submits:N`: the
/// first N submissions run, every later one fails with [`VulkanError::DeviceLost`] as a lost
/// device does). Never set in production: the daemon's unit and configs do not, an armed
/// context logs a warning when it opens, and a malformed value is an error, not ignored.
pub const FAULT_ENV: &str = "WHEAT3DGS_VK_FAULT";

/// Parses a [`FAULT_ENV`] value: the number of submissions that succeed.
pub fn parse_fault(spec: &str) -> Result<u64, VulkanError> {
    let bad = || VulkanError::BadFault { found: spec.to_string() };
    let n = spec.trim().strip_prefix("device_lost_after_submits:").ok_or_else(bad)?;
    n.trim().parse::<u64>().map_err(|_| bad())
}

/// Smallest subgroup size the kernels accept (their shared-memory partial sums are sized for
/// at most `256 / 8` subgroups per workgroup).
pub const MIN_SUBGROUP_SIZE: u32 = 8;

fn vk_err(call: &'static str) -> impl Fn(vk::Result) -> VulkanError {
    move |result| match result {
        vk::Result::ERROR_DEVICE_LOST => VulkanError::DeviceLost { call },
        result => VulkanError::Vk { call, result },
    }
}

/// The loader and an instance (shared by [`devices`] and [`VulkanContext::new`]).
struct InstanceHandle {
    _entry: ash::Entry,
    instance: ash::Instance,
}

impl InstanceHandle {
    fn new() -> Result<Self, VulkanError> {
        // SAFETY: loading libvulkan runs its initialisation code; the Vulkan loader is designed
        // to be loaded this way, and the entry outlives every object created from it (it is
        // kept in this struct next to the instance).
        let entry = unsafe { ash::Entry::load() }.map_err(|e| VulkanError::Loader(e.to_string()))?;
        let app = vk::ApplicationInfo::default()
            .application_name(c"wheat3dgs")
            .engine_name(c"wheat3dgs")
            .api_version(vk::API_VERSION_1_2);
        let info = vk::InstanceCreateInfo::default().application_info(&app);
        // SAFETY: `info` and `app` are valid for the call; no allocation callbacks.
        let instance = unsafe { entry.create_instance(&info, None) }.map_err(|e| match e {
            // The loader's answer when no driver (ICD) is installed.
            vk::Result::ERROR_INCOMPATIBLE_DRIVER => VulkanError::NoDevice,
            e => VulkanError::Vk { call: "vkCreateInstance", result: e },
        })?;
        Ok(Self { _entry: entry, instance })
    }

    fn physical_devices(&self) -> Result<Vec<vk::PhysicalDevice>, VulkanError> {
        // SAFETY: the instance is valid.
        unsafe { self.instance.enumerate_physical_devices() }.map_err(vk_err("vkEnumeratePhysicalDevices"))
    }

    /// Properties, suitability and compute queue family of a physical device.
    fn describe(&self, index: usize, pd: vk::PhysicalDevice) -> (DeviceInfo, Option<u32>) {
        let inst = &self.instance;
        // SAFETY: `pd` comes from this instance.
        let api = unsafe { inst.get_physical_device_properties(pd) }.api_version;
        let mut sub = vk::PhysicalDeviceSubgroupProperties::default();
        let mut drv = vk::PhysicalDeviceDriverProperties::default();
        let mut props2 = vk::PhysicalDeviceProperties2::default().push_next(&mut sub);
        let has_driver = vk::api_version_major(api) > 1 || vk::api_version_minor(api) >= 2;
        if has_driver {
            props2 = props2.push_next(&mut drv);
        }
        // SAFETY: `pd` comes from this instance; `props2` chains the subgroup properties of
        // Vulkan 1.1, which the instance was created for (1.2 requested; older devices are
        // reported as unsuitable below and their extra fields stay zero), and the driver
        // properties only on a device of Vulkan 1.2 or newer, where they are core.
        unsafe { inst.get_physical_device_properties2(pd, &mut props2) };
        let p = props2.properties;
        let driver = if has_driver {
            let text = |c: Result<&std::ffi::CStr, _>| {
                c.map(|s: &std::ffi::CStr| s.to_string_lossy().trim().to_string()).unwrap_or_default()
            };
            let (name, info) = (text(drv.driver_name_as_c_str()), text(drv.driver_info_as_c_str()));
            [name, info].into_iter().filter(|s| !s.is_empty()).collect::<Vec<_>>().join(" ")
        } else {
            String::new()
        };
        let sub = (sub.subgroup_size, sub.supported_stages, sub.supported_operations);
        let name = p.device_name_as_c_str().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
        let v = p.api_version;
        // SAFETY: `pd` comes from this instance.
        let exts = unsafe { inst.enumerate_device_extension_properties(pd) }.unwrap_or_default();
        let has_push =
            exts.iter().any(|e| e.extension_name_as_c_str() == Ok(ash::khr::push_descriptor::NAME));
        // SAFETY: `pd` comes from this instance.
        let families = unsafe { inst.get_physical_device_queue_family_properties(pd) };
        let family =
            families.iter().position(|f| f.queue_flags.contains(vk::QueueFlags::COMPUTE)).map(|i| i as u32);
        let mut why = Vec::new();
        if vk::api_version_major(v) == 1 && vk::api_version_minor(v) < 1 {
            why.push("Vulkan 1.1 or newer required".to_string());
        }
        if family.is_none() {
            why.push("no compute queue".into());
        }
        if !has_push {
            why.push("VK_KHR_push_descriptor missing".into());
        }
        if !sub.1.contains(vk::ShaderStageFlags::COMPUTE)
            || !sub.2.contains(
                vk::SubgroupFeatureFlags::BASIC
                    | vk::SubgroupFeatureFlags::VOTE
                    | vk::SubgroupFeatureFlags::ARITHMETIC,
            )
        {
            why.push("subgroup vote and arithmetic in compute shaders required".into());
        }
        if sub.0 < MIN_SUBGROUP_SIZE {
            why.push(format!("subgroup size {} below {MIN_SUBGROUP_SIZE}", sub.0));
        }
        if p.limits.max_compute_shared_memory_size < 16 * 1024 + 4096 {
            why.push(format!("only {} bytes of shared memory", p.limits.max_compute_shared_memory_size));
        }
        if p.limits.max_compute_work_group_invocations < 256 {
            why.push("workgroups of 256 invocations required".into());
        }
        if p.limits.max_push_constants_size < 128 {
            why.push("128 bytes of push constants required".into());
        }
        let info = DeviceInfo {
            index,
            name,
            kind: DeviceKind::from_vk(p.device_type),
            driver,
            api_version: (vk::api_version_major(v), vk::api_version_minor(v), vk::api_version_patch(v)),
            subgroup_size: sub.0,
            max_shared_memory: p.limits.max_compute_shared_memory_size,
            max_storage_buffer_range: p.limits.max_storage_buffer_range,
            unsuitable: (!why.is_empty()).then(|| why.join(", ")),
        };
        (info, family)
    }
}

impl Drop for InstanceHandle {
    fn drop(&mut self) {
        // SAFETY: every object created from the instance has been destroyed (the context
        // destroys its device first, see `Inner::drop`).
        unsafe { self.instance.destroy_instance(None) };
    }
}

/// Lists the physical devices (with why a device is unusable, if it is).
pub fn devices() -> Result<Vec<DeviceInfo>, VulkanError> {
    let inst = InstanceHandle::new()?;
    Ok(inst.physical_devices()?.into_iter().enumerate().map(|(i, pd)| inst.describe(i, pd).0).collect())
}

/// Device state shared by buffers and kernels (destroyed when the last of them goes).
pub(crate) struct Inner {
    device: ash::Device,
    push: ash::khr::push_descriptor::Device,
    allocator: ManuallyDrop<Mutex<Allocator>>,
    queue: vk::Queue,
    cmd_pool: vk::CommandPool,
    cmd: vk::CommandBuffer,
    fence: vk::Fence,
    query_pool: vk::QueryPool,
    timestamp_period_ns: f32,
    timestamps: bool,
    /// Serialises [`VulkanContext::run`] (one command buffer per context).
    run_lock: Mutex<()>,
    /// Submissions so far, and how many may run before the device is lost by fault injection
    /// (`u64::MAX`: never; see [`FAULT_ENV`] and [`VulkanContext::inject_device_lost_after`]).
    submits: std::sync::atomic::AtomicU64,
    lose_after: std::sync::atomic::AtomicU64,
    /// Bytes of live buffers, and the most there ever were.
    live_bytes: std::sync::atomic::AtomicU64,
    peak_bytes: std::sync::atomic::AtomicU64,
    instance: ManuallyDrop<InstanceHandle>,
}

impl Drop for Inner {
    fn drop(&mut self) {
        // SAFETY: all buffers and kernels hold an `Arc<Inner>`, so none is alive now; the device
        // is idle after `device_wait_idle`; objects are destroyed children first, then the
        // device, then the instance.
        unsafe {
            let _ = self.device.device_wait_idle();
            ManuallyDrop::drop(&mut self.allocator);
            self.device.destroy_query_pool(self.query_pool, None);
            self.device.destroy_fence(self.fence, None);
            self.device.destroy_command_pool(self.cmd_pool, None);
            self.device.destroy_device(None);
            ManuallyDrop::drop(&mut self.instance);
        }
    }
}

/// Timestamp slots per submission.
const MAX_MARKS: u32 = 128;

/// An opened device with its compute queue. Cheap to clone (shared handle).
#[derive(Clone)]
pub struct VulkanContext {
    inner: Arc<Inner>,
    info: DeviceInfo,
}

impl fmt::Debug for VulkanContext {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("VulkanContext").field("device", &self.info).finish()
    }
}

impl VulkanContext {
    /// Opens the device `sel` picks (see [`DeviceSelector`]).
    pub fn new(sel: &DeviceSelector) -> Result<Self, VulkanError> {
        let inst = InstanceHandle::new()?;
        let pds = inst.physical_devices()?;
        let described: Vec<(DeviceInfo, Option<u32>)> =
            pds.iter().enumerate().map(|(i, &pd)| inst.describe(i, pd)).collect();
        let list: Vec<DeviceInfo> = described.iter().map(|d| d.0.clone()).collect();
        let idx = select_device(&list, sel)?;
        let (info, family) = described[idx].clone();
        let family = family.ok_or_else(|| VulkanError::Unsuitable {
            name: info.name.clone(),
            why: "no compute queue".into(),
        })?;
        let physical = pds[idx];
        let fault = match std::env::var(FAULT_ENV) {
            Ok(spec) if !spec.trim().is_empty() => Some(parse_fault(&spec)?),
            _ => None,
        };
        let ctx = Self::open(inst, physical, family, info)?;
        if let Some(n) = fault {
            tracing::warn!("{FAULT_ENV} is set: the Vulkan device will be lost after {n} submissions (fault injection for tests)");
            ctx.inject_device_lost_after(n);
        }
        Ok(ctx)
    }

    /// Fault injection for tests: the next `n` submissions ([`Self::run`]) run, every later
    /// one fails with [`VulkanError::DeviceLost`] without reaching the device, as on a lost
    /// device. Counts from the submissions made so far.
    pub fn inject_device_lost_after(&self, n: u64) {
        use std::sync::atomic::Ordering::Relaxed;
        let done = self.inner.submits.load(Relaxed);
        self.inner.lose_after.store(done.saturating_add(n), Relaxed);
    }

    /// Submissions made so far ([`Self::run`] calls that reached the submit).
    pub fn submissions(&self) -> u64 {
        self.inner.submits.load(std::sync::atomic::Ordering::Relaxed)
    }

    fn open(
        inst: InstanceHandle,
        physical: vk::PhysicalDevice,
        family: u32,
        info: DeviceInfo,
    ) -> Result<Self, VulkanError> {
        let priorities = [1.0f32];
        let queue_info =
            [vk::DeviceQueueCreateInfo::default().queue_family_index(family).queue_priorities(&priorities)];
        let exts = [ash::khr::push_descriptor::NAME.as_ptr()];
        let create =
            vk::DeviceCreateInfo::default().queue_create_infos(&queue_info).enabled_extension_names(&exts);
        let instance = &inst.instance;
        // SAFETY: `physical` belongs to `instance`; the queue family index was reported by it;
        // the enabled extension is supported (checked in `describe`).
        let device =
            unsafe { instance.create_device(physical, &create, None) }.map_err(vk_err("vkCreateDevice"))?;
        let push = ash::khr::push_descriptor::Device::new(instance, &device);
        // SAFETY: queue 0 of `family` was requested above.
        let queue = unsafe { device.get_device_queue(family, 0) };
        // SAFETY: `physical` belongs to `instance`.
        let (props, families) = unsafe {
            (
                instance.get_physical_device_properties(physical),
                instance.get_physical_device_queue_family_properties(physical),
            )
        };
        let timestamps = props.limits.timestamp_compute_and_graphics == vk::TRUE
            && families[family as usize].timestamp_valid_bits > 0;
        let pool_info = vk::CommandPoolCreateInfo::default()
            .queue_family_index(family)
            .flags(vk::CommandPoolCreateFlags::RESET_COMMAND_BUFFER);
        // SAFETY (this block): plain object creation on a valid device; on error the already
        // created objects are leaked only until the process ends (creation failures are fatal).
        let (cmd_pool, cmd, fence, query_pool) = unsafe {
            let cmd_pool =
                device.create_command_pool(&pool_info, None).map_err(vk_err("vkCreateCommandPool"))?;
            let alloc = vk::CommandBufferAllocateInfo::default()
                .command_pool(cmd_pool)
                .level(vk::CommandBufferLevel::PRIMARY)
                .command_buffer_count(1);
            let cmd = device.allocate_command_buffers(&alloc).map_err(vk_err("vkAllocateCommandBuffers"))?[0];
            let fence = device
                .create_fence(&vk::FenceCreateInfo::default(), None)
                .map_err(vk_err("vkCreateFence"))?;
            let qp = vk::QueryPoolCreateInfo::default()
                .query_type(vk::QueryType::TIMESTAMP)
                .query_count(MAX_MARKS);
            let query_pool = device.create_query_pool(&qp, None).map_err(vk_err("vkCreateQueryPool"))?;
            (cmd_pool, cmd, fence, query_pool)
        };
        let allocator = Allocator::new(&AllocatorCreateDesc {
            instance: instance.clone(),
            device: device.clone(),
            physical_device: physical,
            debug_settings: Default::default(),
            buffer_device_address: false,
            allocation_sizes: Default::default(),
        })
        .map_err(|e| VulkanError::Memory(e.to_string()))?;
        let inner = Inner {
            device,
            push,
            allocator: ManuallyDrop::new(Mutex::new(allocator)),
            queue,
            cmd_pool,
            cmd,
            fence,
            query_pool,
            timestamp_period_ns: props.limits.timestamp_period,
            timestamps,
            run_lock: Mutex::new(()),
            submits: Default::default(),
            lose_after: std::sync::atomic::AtomicU64::new(u64::MAX),
            live_bytes: Default::default(),
            peak_bytes: Default::default(),
            instance: ManuallyDrop::new(inst),
        };
        Ok(Self { inner: Arc::new(inner), info })
    }

    /// The opened device.
    pub fn info(&self) -> &DeviceInfo {
        &self.info
    }

    /// Whether [`Recorder::mark`] records GPU timestamps (else [`RunTimings`] has only the
    /// wall-clock time of the whole run).
    pub fn has_timestamps(&self) -> bool {
        self.inner.timestamps
    }

    /// Bytes of the buffers alive now (device-local and staging).
    pub fn allocated_bytes(&self) -> u64 {
        self.inner.live_bytes.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// The largest [`Self::allocated_bytes`] since the context was opened.
    pub fn peak_allocated_bytes(&self) -> u64 {
        self.inner.peak_bytes.load(std::sync::atomic::Ordering::Relaxed)
    }

    /// A device-local buffer of at least `bytes` bytes (rounded up to 16; contents undefined).
    pub fn buffer(&self, name: &str, bytes: u64) -> Result<GpuBuffer, VulkanError> {
        GpuBuffer::new(self, name, bytes, MemoryLocation::GpuOnly)
    }

    /// A device buffer holding `data`.
    pub fn buffer_from<T: bytemuck::Pod>(&self, name: &str, data: &[T]) -> Result<GpuBuffer, VulkanError> {
        let b = self.buffer(name, std::mem::size_of_val(data) as u64)?;
        self.upload(&b, data)?;
        Ok(b)
    }

    /// Copies `data` to the start of `buf`.
    pub fn upload<T: bytemuck::Pod>(&self, buf: &GpuBuffer, data: &[T]) -> Result<(), VulkanError> {
        let bytes: &[u8] = bytemuck::cast_slice(data);
        if bytes.len() as u64 > buf.size {
            return Err(VulkanError::BufferTooSmall {
                name: buf.name.clone(),
                size: buf.size,
                needed: bytes.len() as u64,
            });
        }
        if bytes.is_empty() {
            return Ok(());
        }
        if buf.write_mapped(bytes) {
            return Ok(());
        }
        let staging = GpuBuffer::new(self, "staging upload", bytes.len() as u64, MemoryLocation::CpuToGpu)?;
        if !staging.write_mapped(bytes) {
            return Err(VulkanError::Memory("staging buffer is not host-visible".into()));
        }
        self.run(|r| r.copy(&staging, buf, bytes.len() as u64))?;
        Ok(())
    }

    /// Reads the first `len` elements of `buf`.
    pub fn download<T: bytemuck::Pod>(&self, buf: &GpuBuffer, len: usize) -> Result<Vec<T>, VulkanError> {
        self.download_at(buf, 0, len)
    }

    /// Reads `len` elements of `buf` starting at element `first`.
    pub fn download_at<T: bytemuck::Pod>(
        &self,
        buf: &GpuBuffer,
        first: usize,
        len: usize,
    ) -> Result<Vec<T>, VulkanError> {
        let mut out = vec![T::zeroed(); len];
        let bytes: &mut [u8] = bytemuck::cast_slice_mut(&mut out);
        let offset = (first * std::mem::size_of::<T>()) as u64;
        let needed = offset + bytes.len() as u64;
        if needed > buf.size {
            return Err(VulkanError::BufferTooSmall { name: buf.name.clone(), size: buf.size, needed });
        }
        if bytes.is_empty() || buf.read_mapped(offset, bytes) {
            return Ok(out);
        }
        let staging = GpuBuffer::new(self, "staging download", bytes.len() as u64, MemoryLocation::GpuToCpu)?;
        self.run(|r| r.copy_region(buf, offset, &staging, 0, bytes.len() as u64))?;
        if !staging.read_mapped(0, bytes) {
            return Err(VulkanError::Memory("staging buffer is not host-visible".into()));
        }
        Ok(out)
    }

    /// Records commands with `f`, submits them and waits for completion.
    pub fn run(&self, f: impl FnOnce(&mut Recorder<'_>)) -> Result<RunTimings, VulkanError> {
        let inner = &*self.inner;
        let d = &inner.device;
        let _guard = inner.run_lock.lock().map_err(|_| VulkanError::Memory("run lock poisoned".into()))?;
        // SAFETY: the command buffer and fence belong to this device; the run lock is held, and
        // the previous run waited on the fence, so the command buffer is not in use.
        unsafe {
            d.reset_command_buffer(inner.cmd, vk::CommandBufferResetFlags::empty())
                .map_err(vk_err("vkResetCommandBuffer"))?;
            let begin =
                vk::CommandBufferBeginInfo::default().flags(vk::CommandBufferUsageFlags::ONE_TIME_SUBMIT);
            d.begin_command_buffer(inner.cmd, &begin).map_err(vk_err("vkBeginCommandBuffer"))?;
            if inner.timestamps {
                d.cmd_reset_query_pool(inner.cmd, inner.query_pool, 0, MAX_MARKS);
            }
        }
        let mut rec = Recorder { ctx: self, marks: Vec::new() };
        f(&mut rec);
        let marks = rec.marks;
        {
            use std::sync::atomic::Ordering::Relaxed;
            if inner.submits.fetch_add(1, Relaxed) >= inner.lose_after.load(Relaxed) {
                // Injected (tests only): the command buffer stays unsubmitted; the next run
                // resets it.
                return Err(VulkanError::DeviceLost {
                    call: "vkQueueSubmit (injected by WHEAT3DGS_VK_FAULT)",
                });
            }
        }
        let start = Instant::now();
        // SAFETY: recording is complete; the submit info points at one command buffer that is
        // valid until the fence wait returns.
        unsafe {
            d.end_command_buffer(inner.cmd).map_err(vk_err("vkEndCommandBuffer"))?;
            let cmds = [inner.cmd];
            let submit = [vk::SubmitInfo::default().command_buffers(&cmds)];
            d.reset_fences(&[inner.fence]).map_err(vk_err("vkResetFences"))?;
            d.queue_submit(inner.queue, &submit, inner.fence).map_err(vk_err("vkQueueSubmit"))?;
            d.wait_for_fences(&[inner.fence], true, u64::MAX).map_err(vk_err("vkWaitForFences"))?;
        }
        let wall_ms = start.elapsed().as_secs_f64() * 1e3;
        let mut gpu = Vec::new();
        if inner.timestamps && !marks.is_empty() {
            let mut ticks = vec![0u64; marks.len()];
            // SAFETY: queries 0..marks.len() were written in this submission, which has
            // completed (fence), so WAIT returns at once.
            unsafe {
                d.get_query_pool_results(
                    inner.query_pool,
                    0,
                    &mut ticks,
                    vk::QueryResultFlags::TYPE_64 | vk::QueryResultFlags::WAIT,
                )
            }
            .map_err(vk_err("vkGetQueryPoolResults"))?;
            let ns = inner.timestamp_period_ns as f64;
            for k in 1..marks.len() {
                gpu.push((marks[k], ticks[k].saturating_sub(ticks[k - 1]) as f64 * ns * 1e-6));
            }
        }
        Ok(RunTimings { wall_ms, marks: gpu })
    }

    /// Creates a compute kernel from SPIR-V with `bindings` storage buffers (bindings `0..n` of
    /// set 0) and `push_bytes` bytes of push constants.
    pub fn kernel(
        &self,
        name: &'static str,
        spirv: &[u8],
        bindings: u32,
        push_bytes: u32,
    ) -> Result<Kernel, VulkanError> {
        Kernel::new(self, name, spirv, bindings, push_bytes)
    }
}

/// Timing of one [`VulkanContext::run`].
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RunTimings {
    /// Submit to fence signal, host clock.
    pub wall_ms: f64,
    /// GPU time between consecutive [`Recorder::mark`]s, labelled with the later mark.
    pub marks: Vec<(&'static str, f64)>,
}

/// A device buffer. Freed on drop.
pub struct GpuBuffer {
    inner: Arc<Inner>,
    buffer: vk::Buffer,
    allocation: Option<Allocation>,
    size: u64,
    name: String,
}

impl fmt::Debug for GpuBuffer {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "GpuBuffer({:?}, {} bytes)", self.name, self.size)
    }
}

impl GpuBuffer {
    fn new(
        ctx: &VulkanContext,
        name: &str,
        bytes: u64,
        location: MemoryLocation,
    ) -> Result<Self, VulkanError> {
        let size = bytes.max(16).div_ceil(16) * 16;
        let range = ctx.info.max_storage_buffer_range as u64;
        if location == MemoryLocation::GpuOnly && size > range {
            return Err(VulkanError::BufferTooLarge { name: name.to_string(), size, max: range });
        }
        let inner = ctx.inner.clone();
        let d = &inner.device;
        let usage = vk::BufferUsageFlags::STORAGE_BUFFER
            | vk::BufferUsageFlags::TRANSFER_SRC
            | vk::BufferUsageFlags::TRANSFER_DST;
        let info =
            vk::BufferCreateInfo::default().size(size).usage(usage).sharing_mode(vk::SharingMode::EXCLUSIVE);
        // SAFETY: valid create info on a valid device.
        let buffer = unsafe { d.create_buffer(&info, None) }.map_err(vk_err("vkCreateBuffer"))?;
        // SAFETY: `buffer` was just created on this device.
        let requirements = unsafe { d.get_buffer_memory_requirements(buffer) };
        let alloc = inner
            .allocator
            .lock()
            .map_err(|_| VulkanError::Memory("allocator lock poisoned".into()))?
            .allocate(&AllocationCreateDesc {
                name,
                requirements,
                location,
                linear: true,
                allocation_scheme: AllocationScheme::GpuAllocatorManaged,
            });
        let allocation = match alloc {
            Ok(a) => a,
            Err(e) => {
                // SAFETY: the buffer is unbound and unused.
                unsafe { d.destroy_buffer(buffer, None) };
                return Err(VulkanError::Memory(format!("{name} ({size} bytes): {e}")));
            }
        };
        // SAFETY: the allocation satisfies the buffer's requirements (gpu-allocator contract)
        // and is bound once.
        let bound = unsafe { d.bind_buffer_memory(buffer, allocation.memory(), allocation.offset()) };
        let out =
            Self { inner: inner.clone(), buffer, allocation: Some(allocation), size, name: name.to_string() };
        {
            use std::sync::atomic::Ordering::Relaxed;
            let live = inner.live_bytes.fetch_add(size, Relaxed) + size;
            inner.peak_bytes.fetch_max(live, Relaxed);
        }
        bound.map_err(vk_err("vkBindBufferMemory"))?;
        Ok(out)
    }

    /// Size in bytes (a multiple of 16, at least the size asked for).
    pub fn size(&self) -> u64 {
        self.size
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    /// The host mapping, when the memory is host-visible and coherent (no flush needed).
    fn coherent_ptr(&self) -> Option<std::ptr::NonNull<std::ffi::c_void>> {
        let a = self.allocation.as_ref()?;
        a.memory_properties()
            .contains(vk::MemoryPropertyFlags::HOST_COHERENT)
            .then_some(a.mapped_ptr())
            .flatten()
    }

    /// Writes `bytes` at the start through the host mapping; `false` when not host-visible.
    fn write_mapped(&self, bytes: &[u8]) -> bool {
        let Some(ptr) = self.coherent_ptr() else { return false };
        // SAFETY: the mapping covers `size >= bytes.len()` bytes (checked by callers); runs are
        // synchronous, so the device is not accessing the buffer now; the memory is coherent.
        unsafe { std::ptr::copy_nonoverlapping(bytes.as_ptr(), ptr.as_ptr().cast::<u8>(), bytes.len()) };
        true
    }

    /// Reads `out.len()` bytes from byte `offset` through the host mapping; `false` when not
    /// host-visible.
    fn read_mapped(&self, offset: u64, out: &mut [u8]) -> bool {
        let Some(ptr) = self.coherent_ptr() else { return false };
        // SAFETY: as in `write_mapped` (callers check `offset + out.len() <= size`); the device
        // finished writing (fence waited).
        unsafe {
            std::ptr::copy_nonoverlapping(
                ptr.as_ptr().cast::<u8>().add(offset as usize),
                out.as_mut_ptr(),
                out.len(),
            )
        };
        true
    }
}

impl Drop for GpuBuffer {
    fn drop(&mut self) {
        self.inner.live_bytes.fetch_sub(self.size, std::sync::atomic::Ordering::Relaxed);
        if let Some(a) = self.allocation.take() {
            if let Ok(mut alloc) = self.inner.allocator.lock() {
                let _ = alloc.free(a);
            }
        }
        // SAFETY: runs are synchronous, so the device no longer uses the buffer.
        unsafe { self.inner.device.destroy_buffer(self.buffer, None) };
    }
}

/// A compute pipeline with its push-descriptor set layout.
pub struct Kernel {
    inner: Arc<Inner>,
    name: &'static str,
    set_layout: vk::DescriptorSetLayout,
    layout: vk::PipelineLayout,
    pipeline: vk::Pipeline,
    bindings: u32,
    push_bytes: u32,
}

impl fmt::Debug for Kernel {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "Kernel({})", self.name)
    }
}

impl Kernel {
    fn new(
        ctx: &VulkanContext,
        name: &'static str,
        spirv: &[u8],
        bindings: u32,
        push_bytes: u32,
    ) -> Result<Self, VulkanError> {
        let words = ash::util::read_spv(&mut std::io::Cursor::new(spirv))
            .map_err(|e| VulkanError::Shader { name, msg: e.to_string() })?;
        let inner = ctx.inner.clone();
        let d = &inner.device;
        let binds: Vec<vk::DescriptorSetLayoutBinding> = (0..bindings)
            .map(|b| {
                vk::DescriptorSetLayoutBinding::default()
                    .binding(b)
                    .descriptor_type(vk::DescriptorType::STORAGE_BUFFER)
                    .descriptor_count(1)
                    .stage_flags(vk::ShaderStageFlags::COMPUTE)
            })
            .collect();
        let set_info = vk::DescriptorSetLayoutCreateInfo::default()
            .flags(vk::DescriptorSetLayoutCreateFlags::PUSH_DESCRIPTOR_KHR)
            .bindings(&binds);
        let ranges = [vk::PushConstantRange::default()
            .stage_flags(vk::ShaderStageFlags::COMPUTE)
            .offset(0)
            .size(push_bytes)];
        // SAFETY (this block): object creation on a valid device from valid create infos; the
        // SPIR-V was produced and validated by naga at build time; the shader module is
        // destroyed once the pipeline exists (allowed by the spec).
        unsafe {
            let set_layout = d
                .create_descriptor_set_layout(&set_info, None)
                .map_err(vk_err("vkCreateDescriptorSetLayout"))?;
            let layouts = [set_layout];
            let mut pl = vk::PipelineLayoutCreateInfo::default().set_layouts(&layouts);
            if push_bytes > 0 {
                pl = pl.push_constant_ranges(&ranges);
            }
            let layout = d.create_pipeline_layout(&pl, None).map_err(vk_err("vkCreatePipelineLayout"))?;
            let module = d
                .create_shader_module(&vk::ShaderModuleCreateInfo::default().code(&words), None)
                .map_err(vk_err("vkCreateShaderModule"))?;
            let stage = vk::PipelineShaderStageCreateInfo::default()
                .stage(vk::ShaderStageFlags::COMPUTE)
                .module(module)
                .name(c"main");
            let info = [vk::ComputePipelineCreateInfo::default().stage(stage).layout(layout)];
            let res = d.create_compute_pipelines(vk::PipelineCache::null(), &info, None);
            d.destroy_shader_module(module, None);
            let pipeline = match res {
                Ok(p) => p[0],
                Err((_, e)) => {
                    d.destroy_pipeline_layout(layout, None);
                    d.destroy_descriptor_set_layout(set_layout, None);
                    return Err(VulkanError::Shader {
                        name,
                        msg: format!("vkCreateComputePipelines failed: {e}"),
                    });
                }
            };
            Ok(Self { inner: inner.clone(), name, set_layout, layout, pipeline, bindings, push_bytes })
        }
    }

    pub fn name(&self) -> &'static str {
        self.name
    }
}

impl Drop for Kernel {
    fn drop(&mut self) {
        // SAFETY: runs are synchronous, so no command buffer in flight uses the pipeline.
        unsafe {
            self.inner.device.destroy_pipeline(self.pipeline, None);
            self.inner.device.destroy_pipeline_layout(self.layout, None);
            self.inner.device.destroy_descriptor_set_layout(self.set_layout, None);
        }
    }
}

/// Workgroup grid for `groups` workgroups along x, split into `(x, y)` when above the 65 535
/// guaranteed per dimension (shaders linearise `id.x + id.y * num_workgroups.x` and return for
/// ids past their item count).
pub fn grid_1d(groups: u32) -> [u32; 3] {
    const MAX: u32 = 65_535;
    if groups <= MAX {
        [groups, 1, 1]
    } else {
        let y = groups.div_ceil(MAX);
        [groups.div_ceil(y), y, 1]
    }
}

/// Records commands into the context's command buffer (see [`VulkanContext::run`]). Every
/// command is followed by a full compute/transfer memory barrier, so commands see the results
/// of the ones before them.
pub struct Recorder<'a> {
    ctx: &'a VulkanContext,
    marks: Vec<&'static str>,
}

impl Recorder<'_> {
    fn barrier(&self) {
        let inner = &*self.ctx.inner;
        let stages = vk::PipelineStageFlags::COMPUTE_SHADER | vk::PipelineStageFlags::TRANSFER;
        let mb = [vk::MemoryBarrier::default()
            .src_access_mask(vk::AccessFlags::SHADER_WRITE | vk::AccessFlags::TRANSFER_WRITE)
            .dst_access_mask(
                vk::AccessFlags::SHADER_READ
                    | vk::AccessFlags::SHADER_WRITE
                    | vk::AccessFlags::TRANSFER_READ
                    | vk::AccessFlags::TRANSFER_WRITE,
            )];
        // SAFETY: the command buffer is in the recording state for the life of the recorder.
        unsafe {
            inner.device.cmd_pipeline_barrier(
                inner.cmd,
                stages,
                stages,
                vk::DependencyFlags::empty(),
                &mb,
                &[],
                &[],
            )
        };
    }

    /// Dispatches `k` over `groups` workgroups with `bufs` bound to bindings `0..` and `push`
    /// as push constants (its length must be the kernel's push size). Zero groups record
    /// nothing. Panics if the binding count or push size disagree with the kernel (a
    /// programming error, not an input error).
    pub fn dispatch(&mut self, k: &Kernel, bufs: &[&GpuBuffer], push: &[u8], groups: [u32; 3]) {
        assert_eq!(bufs.len() as u32, k.bindings, "kernel {} takes {} buffers", k.name, k.bindings);
        assert_eq!(push.len() as u32, k.push_bytes, "kernel {} takes {} push bytes", k.name, k.push_bytes);
        if groups.contains(&0) {
            return;
        }
        let inner = &*self.ctx.inner;
        let infos: Vec<[vk::DescriptorBufferInfo; 1]> = bufs
            .iter()
            .map(|b| [vk::DescriptorBufferInfo::default().buffer(b.buffer).offset(0).range(vk::WHOLE_SIZE)])
            .collect();
        let writes: Vec<vk::WriteDescriptorSet> = infos
            .iter()
            .enumerate()
            .map(|(i, info)| {
                vk::WriteDescriptorSet::default()
                    .dst_binding(i as u32)
                    .descriptor_type(vk::DescriptorType::STORAGE_BUFFER)
                    .buffer_info(info)
            })
            .collect();
        // SAFETY: recording state; the pipeline, layout and buffers are alive for the whole run
        // (borrowed by the caller); the writes match the layout's bindings (asserted above);
        // the push range matches the layout's.
        unsafe {
            inner.device.cmd_bind_pipeline(inner.cmd, vk::PipelineBindPoint::COMPUTE, k.pipeline);
            inner.push.cmd_push_descriptor_set(
                inner.cmd,
                vk::PipelineBindPoint::COMPUTE,
                k.layout,
                0,
                &writes,
            );
            if !push.is_empty() {
                inner.device.cmd_push_constants(inner.cmd, k.layout, vk::ShaderStageFlags::COMPUTE, 0, push);
            }
            inner.device.cmd_dispatch(inner.cmd, groups[0], groups[1], groups[2]);
        }
        self.barrier();
    }

    /// Fills all of `buf` with the 32-bit word `value`.
    pub fn fill(&mut self, buf: &GpuBuffer, value: u32) {
        let inner = &*self.ctx.inner;
        // SAFETY: recording state; the buffer is alive for the run and has TRANSFER_DST usage.
        unsafe { inner.device.cmd_fill_buffer(inner.cmd, buf.buffer, 0, vk::WHOLE_SIZE, value) };
        self.barrier();
    }

    /// Copies the first `bytes` bytes of `src` to `dst`.
    pub fn copy(&mut self, src: &GpuBuffer, dst: &GpuBuffer, bytes: u64) {
        self.copy_region(src, 0, dst, 0, bytes);
    }

    /// Copies `bytes` bytes from byte `src_offset` of `src` to byte `dst_offset` of `dst`
    /// (clipped to both buffers).
    pub fn copy_region(
        &mut self,
        src: &GpuBuffer,
        src_offset: u64,
        dst: &GpuBuffer,
        dst_offset: u64,
        bytes: u64,
    ) {
        let bytes = bytes.min(src.size.saturating_sub(src_offset)).min(dst.size.saturating_sub(dst_offset));
        if bytes == 0 {
            return;
        }
        let inner = &*self.ctx.inner;
        let region = [vk::BufferCopy::default().src_offset(src_offset).dst_offset(dst_offset).size(bytes)];
        // SAFETY: recording state; both buffers alive for the run, TRANSFER usages set, and
        // the region lies inside both.
        unsafe { inner.device.cmd_copy_buffer(inner.cmd, src.buffer, dst.buffer, &region) };
        self.barrier();
    }

    /// Records a GPU timestamp labelled `label` (the time since the previous mark is reported
    /// under this label). Ignored without timestamp support or past 128 marks.
    pub fn mark(&mut self, label: &'static str) {
        let inner = &*self.ctx.inner;
        if !inner.timestamps || self.marks.len() as u32 >= MAX_MARKS {
            return;
        }
        // SAFETY: recording state; the query index is below the pool size and was reset at
        // the start of this command buffer.
        unsafe {
            inner.device.cmd_write_timestamp(
                inner.cmd,
                vk::PipelineStageFlags::BOTTOM_OF_PIPE,
                inner.query_pool,
                self.marks.len() as u32,
            )
        };
        self.marks.push(label);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dev(index: usize, name: &str, kind: DeviceKind, unsuitable: Option<&str>) -> DeviceInfo {
        DeviceInfo {
            index,
            name: name.into(),
            kind,
            driver: String::new(),
            api_version: (1, 3, 0),
            subgroup_size: 32,
            max_shared_memory: 48 * 1024,
            max_storage_buffer_range: u32::MAX,
            unsuitable: unsuitable.map(String::from),
        }
    }

    #[test]
    fn device_selector_parses_index_name_and_auto() {
        assert_eq!("".parse::<DeviceSelector>().unwrap(), DeviceSelector::Auto);
        assert_eq!(" AUTO ".parse::<DeviceSelector>().unwrap(), DeviceSelector::Auto);
        assert_eq!("2".parse::<DeviceSelector>().unwrap(), DeviceSelector::Index(2));
        assert_eq!("llvmpipe".parse::<DeviceSelector>().unwrap(), DeviceSelector::Name("llvmpipe".into()));
    }

    #[test]
    fn auto_selection_prefers_discrete_then_integrated_and_skips_unusable() {
        let list = [
            dev(0, "llvmpipe (LLVM 15)", DeviceKind::Cpu, None),
            dev(1, "Intel Iris Xe", DeviceKind::Integrated, None),
            dev(2, "NVIDIA RTX", DeviceKind::Discrete, Some("VK_KHR_push_descriptor missing")),
            dev(3, "AMD Radeon", DeviceKind::Discrete, None),
        ];
        assert_eq!(select_device(&list, &DeviceSelector::Auto).unwrap(), 3);
        assert_eq!(select_device(&list[..3], &DeviceSelector::Auto).unwrap(), 1);
        assert_eq!(select_device(&list[..1], &DeviceSelector::Auto).unwrap(), 0);
        // By index and by case-insensitive name substring.
        assert_eq!(select_device(&list, &DeviceSelector::Index(0)).unwrap(), 0);
        assert_eq!(select_device(&list, &DeviceSelector::Name("radeon".into())).unwrap(), 3);
        // Explicitly choosing an unusable device says why.
        let e = select_device(&list, &DeviceSelector::Index(2)).unwrap_err().to_string();
        assert!(e.contains("NVIDIA RTX") && e.contains("push_descriptor"), "{e}");
        let e = select_device(&list, &DeviceSelector::Name("quadro".into())).unwrap_err().to_string();
        assert!(e.contains("--device \"quadro\"") && e.contains("[3] AMD Radeon"), "{e}");
        let e = select_device(&list, &DeviceSelector::Index(9)).unwrap_err().to_string();
        assert!(e.contains("no Vulkan device matches --device 9"), "{e}");
        assert!(matches!(select_device(&[], &DeviceSelector::Auto), Err(VulkanError::NoDevice)));
        let only_bad = [dev(0, "old", DeviceKind::Discrete, Some("Vulkan 1.1 or newer required"))];
        let e = select_device(&only_bad, &DeviceSelector::Auto).unwrap_err().to_string();
        assert!(e.contains("no usable Vulkan device") && e.contains("Vulkan 1.1"), "{e}");
    }

    /// `--backend auto` over device lists: (devices, selector, expected index or the error's
    /// words). A CPU device (lavapipe) is no GPU; an explicit device must be a GPU.
    #[test]
    fn auto_backend_takes_a_gpu_and_counts_cpu_devices_as_none() {
        let lavapipe = dev(0, "llvmpipe (LLVM 15.0.6, 256 bits)", DeviceKind::Cpu, None);
        let intel = dev(1, "Intel Iris Xe", DeviceKind::Integrated, None);
        let broken = dev(2, "NVIDIA RTX A2000", DeviceKind::Discrete, Some("VK_KHR_push_descriptor missing"));
        let amd = dev(3, "AMD Radeon", DeviceKind::Discrete, None);
        let virt = dev(4, "virtio-gpu venus", DeviceKind::Virtual, None);
        let other = dev(5, "unknown", DeviceKind::Other, None);
        let auto = DeviceSelector::Auto;
        let name = |n: &str| DeviceSelector::Name(n.into());
        type Want = Result<Option<usize>, &'static str>;
        let cases: Vec<(Vec<DeviceInfo>, DeviceSelector, Want)> = vec![
            (vec![], auto.clone(), Ok(None)),
            (vec![lavapipe.clone()], auto.clone(), Ok(None)),
            (vec![lavapipe.clone(), other.clone()], auto.clone(), Ok(None)),
            (vec![lavapipe.clone(), broken.clone()], auto.clone(), Ok(None)),
            (vec![lavapipe.clone(), intel.clone()], auto.clone(), Ok(Some(1))),
            (vec![lavapipe.clone(), intel.clone(), broken.clone(), amd.clone()], auto.clone(), Ok(Some(3))),
            (vec![lavapipe.clone(), virt.clone()], auto.clone(), Ok(Some(4))),
            (vec![virt.clone(), intel.clone()], auto.clone(), Ok(Some(1))),
            (vec![lavapipe.clone(), intel.clone(), amd.clone()], name("intel"), Ok(Some(1))),
            (vec![lavapipe.clone(), intel.clone()], DeviceSelector::Index(1), Ok(Some(1))),
            (vec![lavapipe.clone(), intel.clone()], name("llvmpipe"), Err("is a CPU (software), not a GPU")),
            (vec![lavapipe.clone()], DeviceSelector::Index(0), Err("--backend vulkan trains on any device")),
            (vec![lavapipe.clone(), broken.clone()], name("nvidia"), Err("push_descriptor")),
            (vec![lavapipe.clone()], name("radeon"), Err("no Vulkan device matches --device \"radeon\"")),
            (vec![], DeviceSelector::Index(0), Err("no Vulkan device found")),
        ];
        for (list, sel, want) in cases {
            let got = select_gpu(&list, &sel);
            let names: Vec<&str> = list.iter().map(|d| d.name.as_str()).collect();
            match (got, want) {
                (Ok(g), Ok(w)) => assert_eq!(g, w, "{names:?} {sel}"),
                (Err(e), Err(w)) => assert!(e.to_string().contains(w), "{names:?} {sel}: {e}"),
                (g, w) => panic!("{names:?} {sel}: got {g:?}, expected {w:?}"),
            }
        }
    }

    #[test]
    fn fault_spec_parses_strictly() {
        assert_eq!(parse_fault("device_lost_after_submits:0").unwrap(), 0);
        assert_eq!(parse_fault(" device_lost_after_submits: 40 ").unwrap(), 40);
        for bad in ["", "device_lost", "device_lost_after_submits:", "device_lost_after_submits:-1", "oom:3"]
        {
            let e = parse_fault(bad).unwrap_err().to_string();
            assert!(e.starts_with("WHEAT3DGS_VK_FAULT: expected device_lost_after_submits:N"), "{bad}: {e}");
        }
    }

    #[test]
    fn device_lost_is_its_own_error_whatever_the_call() {
        let e = vk_err("vkWaitForFences")(vk::Result::ERROR_DEVICE_LOST);
        assert!(matches!(e, VulkanError::DeviceLost { call: "vkWaitForFences" }), "{e:?}");
        assert_eq!(e.to_string(), "the Vulkan device was lost (vkWaitForFences: ERROR_DEVICE_LOST)");
        let e = vk_err("vkQueueSubmit")(vk::Result::ERROR_OUT_OF_DEVICE_MEMORY);
        assert!(matches!(e, VulkanError::Vk { .. }), "{e:?}");
    }

    #[test]
    fn grid_splits_large_dispatches() {
        assert_eq!(grid_1d(10), [10, 1, 1]);
        assert_eq!(grid_1d(65_535), [65_535, 1, 1]);
        let g = grid_1d(200_000);
        assert!(g[0] <= 65_535 && g[0] * g[1] >= 200_000, "{g:?}");
    }
}
