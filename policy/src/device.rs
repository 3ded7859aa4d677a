//! Device selection: CUDA when libtorch's CUDA library loads and sees a GPU, the CPU otherwise,
//! with torch's thread pool sized to the machine.

use std::sync::atomic::{AtomicUsize, Ordering};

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

/// Cores torch's thread pool leaves to the rest of the process; see [`reserve_cores`].
static RESERVED_CORES: AtomicUsize = AtomicUsize::new(0);

/// Leaves `cores` CPU cores to the rest of the process when [`select_device`] sizes torch's
/// thread pool (unless `$CREASE_TORCH_THREADS` says otherwise). The window reserves one for
/// its rendering and the rig's control loop: on two cores under a software renderer, a `lite`
/// step took 3.47 s with two torch threads, whose OpenMP barriers wait on a descheduled
/// thread, and 0.62 s with one.
pub fn reserve_cores(cores: usize) {
    RESERVED_CORES.store(cores, Ordering::Relaxed);
}

/// Torch's CPU threads: `$CREASE_TORCH_THREADS` (`requested`) if a positive number, else the
/// cores not reserved, at least one.
fn torch_threads(cores: usize, reserved: usize, requested: Option<&str>) -> usize {
    requested
        .and_then(|v| v.parse::<usize>().ok())
        .filter(|&n| n > 0)
        .unwrap_or_else(|| cores.saturating_sub(reserved).max(1))
}

/// Makes glibc's allocator keep freed memory for reuse rather than hand large blocks back to
/// the kernel. libtorch frees and allocates the same large tensors on every training step;
/// with glibc's defaults each block over the mmap threshold went back to the kernel and came
/// back as fresh pages, zeroed on first touch: 12.8% of a `paper` training run's samples were
/// kernel time. With these settings the bench's DDPM throughput rose 12 to 27% and RKO's 6 to
/// 11% (three alternating pairs, training on the main thread). The process keeps its peak heap
/// instead.
///
/// Every thread created afterwards shares the main arena (`M_ARENA_MAX` 1), so the binary
/// calls this first thing: another thread's arena grows in heaps of at most 64 MiB, and glibc
/// unmaps a heap that a freed block leaves empty, whatever the trim threshold. The bench's
/// training moved onto a worker thread (as the window trains) took 673k and 761k minor page
/// faults and 3.2 s and 2.9 s of kernel time, against 190k and 193k faults and 0.8 s on the
/// main thread, and 191k and 198k faults and 0.5 s and 0.6 s on the worker thread with one
/// arena. Returns whether the allocator took the settings (only glibc has them).
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only changes the allocator's thresholds; any value is valid.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, libc::c_int::MAX) == 1
            && libc::mallopt(libc::M_ARENA_MAX, 1) == 1
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    false
}

/// CUDA device 0 if available, else the CPU; sets torch's CPU threads to the cores not
/// reserved ([`torch_threads`]) and keeps freed memory for reuse ([`keep_freed_memory`]).
pub fn select_device() -> Device {
    keep_freed_memory();
    load_cuda_library();
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let requested = std::env::var(THREADS_ENV).ok();
    let threads = torch_threads(
        cores,
        RESERVED_CORES.load(Ordering::Relaxed),
        requested.as_deref(),
    );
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

#[cfg(all(test, target_os = "linux", target_env = "gnu"))]
mod tests {
    use super::*;

    /// Minor page faults of the calling thread so far.
    fn page_faults() -> i64 {
        // SAFETY: getrusage fills the zeroed struct it is given.
        unsafe {
            let mut usage: libc::rusage = std::mem::zeroed();
            libc::getrusage(libc::RUSAGE_THREAD, &mut usage);
            usage.ru_minflt
        }
    }

    #[test]
    fn torch_gets_the_cores_not_reserved_unless_told_otherwise() {
        assert_eq!(torch_threads(8, 0, None), 8);
        assert_eq!(torch_threads(8, 1, None), 7);
        assert_eq!(torch_threads(2, 1, None), 1);
        assert_eq!(torch_threads(1, 1, None), 1, "never none");
        assert_eq!(torch_threads(8, 1, Some("3")), 3);
        assert_eq!(
            torch_threads(8, 1, Some("0")),
            7,
            "zero is not a thread count"
        );
        assert_eq!(torch_threads(8, 1, Some("many")), 7);
    }

    /// Set in the process that [`freed_large_blocks_are_reused_on_a_worker_thread`] starts.
    const FRESH_PROCESS: &str = "CREASE_TEST_FRESH_PROCESS";

    #[test]
    fn freed_large_blocks_are_reused_on_a_worker_thread() {
        // The check needs threads that start after the settings, in arenas no other test has
        // used: a process of its own.
        if std::env::var_os(FRESH_PROCESS).is_none() {
            let name = "device::tests::freed_large_blocks_are_reused_on_a_worker_thread";
            let run = std::process::Command::new(std::env::current_exe().unwrap())
                .args(["--exact", name, "--test-threads=1"])
                .env(FRESH_PROCESS, "1")
                .output()
                .unwrap();
            let output = String::from_utf8_lossy(&run.stdout);
            assert!(run.status.success(), "in a fresh process: {output}");
            assert!(output.contains("1 passed"), "in a fresh process: {output}");
            return;
        }
        assert!(keep_freed_memory(), "glibc takes the settings");
        // Over glibc's largest automatic mmap threshold (32 MiB), so that its defaults would
        // map and unmap the block every time; with a 24 MiB block kept beside it, more than a
        // thread arena's 64 MiB heap can hold, so that glibc would give it a heap of its own.
        const SIZE: usize = 48 << 20;
        let faults = std::thread::spawn(|| {
            let kept = std::hint::black_box(vec![1u8; 24 << 20]);
            drop(std::hint::black_box(vec![1u8; SIZE]));
            let before = page_faults();
            let again = std::hint::black_box(vec![2u8; SIZE]);
            let faults = page_faults() - before;
            assert_eq!(again[SIZE - 1] + kept[0], 3);
            faults
        })
        .join()
        .unwrap();
        // Fresh pages would fault once per 4 KiB page: 12288 times.
        assert!(faults < (SIZE / 4096 / 4) as i64, "{faults} page faults");
    }
}
