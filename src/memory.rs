//! Giving freed memory back to the system.

/// Hands freed heap pages back to the system. glibc keeps what was freed in its arenas (a
/// dropped keyframe index, the buffers of thousands of closed connections), where the
/// process's resident size would never go down again.
pub fn release_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only walks glibc's own free lists; it takes no pointers from us.
    unsafe {
        libc::malloc_trim(0);
    }
}
