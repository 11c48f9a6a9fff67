//! Backend selection (flex CPU by default, optional GPU), thread pool control and host<->tensor
//! helpers.

pub use burn::tensor::{Bool, Device, Int, Tensor, TensorData};

use crate::{Error, Result};

/// Which burn backend executes tensors.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendKind {
    /// Pure-Rust CPU backend (always available).
    Flex,
    /// burn's wgpu backend (cargo feature `wgpu`).
    Wgpu,
    /// burn's CUDA backend (cargo feature `cuda`).
    Cuda,
}

impl std::str::FromStr for BackendKind {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "flex" | "cpu" => Ok(Self::Flex),
            "wgpu" => Ok(Self::Wgpu),
            "cuda" => Ok(Self::Cuda),
            other => Err(Error::invalid(
                "--backend",
                format!("unknown backend '{other}', expected one of: flex, wgpu, cuda"),
            )),
        }
    }
}

impl BackendKind {
    /// Backends compiled into this binary.
    pub fn available() -> Vec<BackendKind> {
        #[allow(unused_mut)]
        let mut v = vec![BackendKind::Flex];
        #[cfg(feature = "wgpu")]
        v.push(BackendKind::Wgpu);
        #[cfg(feature = "cuda")]
        v.push(BackendKind::Cuda);
        v
    }

    pub fn name(self) -> &'static str {
        match self {
            Self::Flex => "flex (pure-Rust CPU, rayon + SIMD)",
            Self::Wgpu => "wgpu (GPU)",
            Self::Cuda => "cuda (GPU)",
        }
    }
}

/// A device of the given backend (without autodiff; call `.autodiff()` for training).
pub fn device(kind: BackendKind) -> Result<Device> {
    match kind {
        BackendKind::Flex => Ok(Device::flex()),
        #[cfg(feature = "wgpu")]
        BackendKind::Wgpu => Ok(Device::wgpu(Default::default())),
        #[cfg(feature = "cuda")]
        BackendKind::Cuda => Ok(Device::cuda(0)),
        #[allow(unreachable_patterns)]
        other => Err(Error::Backend(format!(
            "--backend: backend '{}' is not compiled into this binary; rebuild with `--features {}`",
            other.name(),
            match other {
                BackendKind::Wgpu => "wgpu",
                BackendKind::Cuda => "cuda",
                BackendKind::Flex => "",
            }
        ))),
    }
}

/// Default CPU device.
pub fn cpu() -> Device {
    Device::flex()
}

/// Stack of each pool thread: the work [`in_pool`] runs there gets more than the main thread's
/// usual 8 MiB (the memory is reserved, not committed, until used).
const POOL_STACK_BYTES: usize = 64 << 20;

/// Configure the global rayon pool used by the CPU backend. `0` means one thread per core.
/// Must be called before any tensor work; a second call with a different count is an error.
pub fn set_threads(n: usize) -> Result<()> {
    let mut b = rayon::ThreadPoolBuilder::new().stack_size(POOL_STACK_BYTES);
    if n > 0 {
        b = b.num_threads(n);
    }
    match b.build_global() {
        Ok(()) => Ok(()),
        Err(_) if n == 0 || rayon::current_num_threads() == n => Ok(()),
        Err(e) => Err(Error::Backend(format!(
            "--threads: the thread pool was already started with {} threads: {e}",
            rayon::current_num_threads()
        ))),
    }
}

/// Makes the C heap keep freed tensor buffers for reuse (glibc on Linux; a no-op elsewhere).
///
/// By default glibc serves every allocation above 128 KiB with a fresh `mmap` and returns it
/// with `munmap` when freed, so each new buffer of the CPU backend is faulted in page by page
/// and zeroed by the kernel: a `[3200, 128] x [128, 640]` product spent 19.6 ms this way against
/// 8.4 ms with the buffers reused (bench/RESULTS.md). This raises the mmap threshold to 32 MiB
/// (glibc's largest) and the trim threshold to 1 GiB, so the process keeps up to 1 GiB of
/// freed memory for the next buffers instead of giving it back at once. It also keeps every
/// thread on the main heap (one arena): the work runs on pool threads ([`in_pool`]), and
/// glibc's per-thread arenas grow in heaps of at most 64 MiB that it unmaps when they empty,
/// which made a batch-400 TRACE denoising step fault its buffers in again (520-530 ms against
/// 370-380 ms on one arena). Call it at start-up, before tensor work; `motionkit` and the
/// benchmarks do.
pub fn tune_allocator() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        const M_TRIM_THRESHOLD: i32 = -1;
        const M_MMAP_THRESHOLD: i32 = -3;
        const M_ARENA_MAX: i32 = -8;
        unsafe extern "C" {
            fn mallopt(param: i32, value: i32) -> i32;
        }
        // SAFETY: mallopt only sets glibc's allocator parameters; it is called with valid
        // parameter numbers and values, and failure (return 0) just keeps the defaults.
        unsafe {
            mallopt(M_TRIM_THRESHOLD, 1 << 30);
            mallopt(M_MMAP_THRESHOLD, 32 << 20);
            mallopt(M_ARENA_MAX, 1);
        }
    }
}

/// Runs `work` on a thread of the global pool and returns its result (a panic in it resumes
/// here). The CPU kernels split their loops over the pool; called from a thread outside it, each
/// parallel loop hands its work to the pool and sleeps until the pool is done, two thread
/// wake-ups per operation. From inside, a loop splits between the pool's threads directly: a
/// batch-16 MLP rollout on 2 threads took 411-432 ms against 482-526 ms (bench/RESULTS.md). The
/// `motionkit` binary and the benchmarks run everything through it, as PyTorch's OpenMP runs
/// its work with the calling thread as one of its threads.
pub fn in_pool<R: Send>(work: impl FnOnce() -> R + Send) -> R {
    rayon::scope(|_| work())
}

/// Threads the CPU backend runs on.
pub fn threads() -> usize {
    rayon::current_num_threads()
}

/// Build a float tensor from host `f32` values (converted to the device's float dtype).
pub fn tensor<const D: usize>(values: Vec<f32>, shape: [usize; D], device: &Device) -> Tensor<D> {
    debug_assert_eq!(
        values.len(),
        shape.iter().product::<usize>(),
        "tensor(): shape/value count mismatch"
    );
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// Build a float tensor from host `f64` values (converted to the device's float dtype).
pub fn tensor_f64<const D: usize>(
    values: Vec<f64>,
    shape: [usize; D],
    device: &Device,
) -> Tensor<D> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// Build an int tensor from host values.
pub fn int_tensor<const D: usize>(
    values: Vec<i64>,
    shape: [usize; D],
    device: &Device,
) -> Tensor<D, Int> {
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// Read a float tensor back as `f32`.
pub fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().convert::<f32>().try_into_vec::<f32>().expect("float tensor readback")
}

/// Read a float tensor back as `f64`.
pub fn to_vec_f64<const D: usize>(t: Tensor<D>) -> Vec<f64> {
    t.into_data().convert::<f64>().try_into_vec::<f64>().expect("float tensor readback")
}

/// Read a one-element tensor as `f64`.
pub fn scalar<const D: usize>(t: Tensor<D>) -> f64 {
    to_vec_f64(t.reshape([1]))[0]
}

/// Build a module with the device's random generator seeded by `seed`, holding a process-wide
/// lock, and materialize every (lazily initialized) parameter before releasing it, so that
/// concurrent initializations in other threads cannot interleave their draws: the same seed
/// always gives the same parameters.
pub fn with_seed<M: burn::module::Module>(
    device: &Device,
    seed: u64,
    init: impl FnOnce() -> M,
) -> M {
    struct Touch;
    impl burn::module::ModuleVisitor for Touch {
        fn visit_float<const D: usize>(&mut self, p: &burn::module::Param<Tensor<D>>) {
            let _ = p.val();
        }
    }
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    let _guard = LOCK.lock().unwrap_or_else(|p| p.into_inner());
    device.seed(seed);
    let m = init();
    m.visit(&mut Touch);
    m
}
