//! Process-wide settings for CPU runs.

/// Keeps freed memory in the process instead of handing it back to the
/// kernel at once.
///
/// A training step allocates and frees the same large activation buffers
/// over and over (CNN-31's dense blocks concatenate `[32, c, 64, 64]`
/// tensors of up to 35 MB). glibc serves every block above its mmap
/// threshold (adaptive, at most 32 MiB) with a fresh mapping and returns
/// it on free, so each one costs page faults and the kernel's zeroing,
/// 20% of a CNN training step's profile. With the threshold raised and
/// trimming deferred, freed blocks are reused. Measured on the 2-core
/// development machine (`docs/performance.md`): CNN-31 training step
/// 12.2 -> 7.5 s, semapp2 tiny 0.80 -> 0.70 s. The cost is that the
/// process keeps its peak heap until it exits.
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
