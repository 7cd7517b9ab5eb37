//! Process-wide settings for CPU runs.

/// Keeps freed memory in the process instead of handing it back to the
/// kernel at once.
///
/// A training step allocates and frees the same large activation buffers
/// over and over (CNN-31's dense blocks concatenate `[32, c, 64, 64]`
/// tensors of up to 35 MB). glibc serves every block above its mmap
/// threshold (adaptive, at most 32 MiB) with a fresh mapping and returns
/// it on free, so each one costs page faults and the kernel's zeroing, a
/// large share of a CNN training step. With the threshold raised and
/// trimming deferred, freed blocks are reused instead of mapped afresh
/// (figures in `docs/performance.md`). The cost is that the process keeps
/// its peak heap until it exits.
///
/// Call it once, early, before threads allocate. The environment variable
/// `SEMAPP_MALLOC=default` leaves the allocator alone (to measure without
/// it). Returns whether the allocator took the settings (always `false`
/// outside glibc).
pub fn keep_freed_memory() -> bool {
    if std::env::var("SEMAPP_MALLOC").as_deref() == Ok("default") {
        return false;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: `mallopt` only changes allocator parameters; it is called
        // with glibc's documented parameter codes and in-range values.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, i32::MAX) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX) == 1
                && libc::mallopt(libc::M_TOP_PAD, 256 << 20) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

/// Makes the calling thread worker 0 of rayon's global thread pool, built
/// with `threads` threads in all, the caller included (`None`: rayon's
/// default, `RAYON_NUM_THREADS` or one per logical CPU). Returns `false`
/// (and changes nothing) if the pool exists already.
///
/// Every kernel on the CPU backend splits its work over that pool. From a
/// thread outside it, each split queues its tasks, wakes the workers and
/// puts the caller to sleep until they finish: thread wake-ups on every
/// operation, hundreds per training step, and a third thread on two cores.
/// From a worker, the caller works on its share at once. The job stays on
/// the calling thread (rather than moving to a pool worker), so its
/// allocations stay in glibc's main arena, which [`keep_freed_memory`]
/// tunes: on a worker, CNN-31's 35 MB buffers would go through a worker
/// arena's 64 MB heaps, which do not keep them for reuse, and its training
/// step would slow down. Saving the wake-ups speeds up training and
/// inference of both the ViTs and the CNN (figures in docs/performance.md).
///
/// Call it once, early, from the thread that runs the work (`main`). That
/// thread stays in the pool for good, and runs other jobs only while it
/// waits on rayon work of its own: jobs queued with `rayon::spawn` or
/// `broadcast` wait for the other workers (with one thread, forever).
pub fn join_thread_pool(threads: Option<usize>) -> bool {
    let mut pool = rayon::ThreadPoolBuilder::new().use_current_thread();
    if let Some(n) = threads {
        pool = pool.num_threads(n);
    }
    pool.build_global().is_ok()
}

#[cfg(test)]
mod tests {
    #[test]
    fn glibc_takes_the_settings() {
        // Process-wide, but harmless for the other tests: it only changes
        // when freed memory goes back to the kernel.
        let took = super::keep_freed_memory();
        let glibc = cfg!(all(target_os = "linux", target_env = "gnu"));
        let opted_out = std::env::var("SEMAPP_MALLOC").as_deref() == Ok("default");
        assert_eq!(took, glibc && !opted_out);
    }
}
