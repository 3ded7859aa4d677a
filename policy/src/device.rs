//! Device selection: CUDA when libtorch's CUDA library loads and sees a GPU, the CPU otherwise,
//! with torch's thread pool sized to the machine.

use tch::Device;

/// Loads `libtorch_cuda.so` (found through the binary's rpath), so that
/// `tch::Cuda::is_available()` can see a GPU: the linker drops the library as unneeded
/// otherwise. Failure is expected on CPU-only installs and ignored.
pub fn load_cuda_library() {
    // SAFETY: dlopen with a valid NUL-terminated name; the handle is deliberately kept open for
    // the life of the process.
    unsafe {
        libc::dlopen(
            c"libtorch_cuda.so".as_ptr(),
            libc::RTLD_NOW | libc::RTLD_GLOBAL,
        );
    }
}

/// Environment variable that overrides the number of torch CPU threads (e.g. `1` on a machine
/// shared with other jobs, where OpenMP threads that wait on each other lose most of their time).
pub const THREADS_ENV: &str = "CREASE_TORCH_THREADS";

/// CUDA device 0 if available, else the CPU; sets torch's CPU threads to the core count (or to
/// `$CREASE_TORCH_THREADS`).
pub fn select_device() -> Device {
    load_cuda_library();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let threads = std::env::var(THREADS_ENV)
        .ok()
        .and_then(|v| v.parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or(cores);
    tch::set_num_threads(threads as i32);
    if tch::Cuda::is_available() {
        Device::Cuda(0)
    } else {
        Device::Cpu
    }
}

/// A short human-readable name: `cuda:0 (NVIDIA ...)`-style or `cpu (N threads)`.
pub fn describe(device: Device) -> String {
    match device {
        Device::Cuda(index) => format!("cuda:{index}"),
        _ => format!("cpu ({} threads)", tch::get_num_threads()),
    }
}
