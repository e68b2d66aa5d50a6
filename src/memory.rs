//! Keeping the process's resident size close to what it uses.
//!
//! glibc's malloc keeps what is freed: in the arena of the thread that freed it, and by default
//! it makes up to eight arenas per core for the many threads here (tokio's workers and blocking
//! pool, rayon, ONNX Runtime's and OpenCV's pools). A keyframe index built on one thread and
//! freed, an import's buffers, a localization's photo and matches: each stays resident in some
//! arena until it is reused there or trimmed. Measured by bench/memory/run.py (see
//! docs/benchmarks.md, issue 15).

use std::sync::atomic::{AtomicBool, Ordering};

/// Most malloc arenas (glibc's `M_ARENA_MAX`; its default is 8 per core). Fewer arenas reuse
/// each other's freed memory instead of each keeping its own: with glibc's default, three
/// projects imported, localized and deleted left 210 MiB resident, with 2 arenas 70 MiB
/// (bench/memory/run.py, docs/benchmarks.md).
pub const MAX_ARENAS: i32 = 2;

/// Sets the allocator up for a long-running service: at most [`MAX_ARENAS`] arenas, unless the
/// environment chose (`MALLOC_ARENA_MAX`, or `GLIBC_TUNABLES` naming `arena_max`). Call it first
/// thing in `main`, before any thread is started: glibc fixes its arena limit when a second
/// thread first allocates.
pub fn configure_allocator() {
    let chosen = std::env::var_os("MALLOC_ARENA_MAX").is_some()
        || std::env::var("GLIBC_TUNABLES").is_ok_and(|t| t.contains("arena_max"));
    if chosen {
        return;
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: mallopt only sets a parameter of glibc's allocator.
    unsafe {
        libc::mallopt(libc::M_ARENA_MAX, MAX_ARENAS);
    }
}

/// Hands freed heap pages back to the system, from every arena. It takes each arena's lock in
/// turn (allocations on other threads wait for it), so call it after large frees, off the async
/// threads, not on every request.
pub fn release_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only walks glibc's own free lists; it takes no pointers from us.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Drops `held`, a cache's handle on something large (a keyframe index, a model's session);
/// when it was the last handle, gives the freed memory back now. Otherwise the request still
/// holding it frees it when it ends, and its end notes that ([`note_freed`]).
pub fn drop_and_release<T>(held: std::sync::Arc<T>) {
    let last = std::sync::Arc::strong_count(&held) == 1;
    drop(held);
    if last {
        release_freed_memory();
    }
}

static FREED: AtomicBool = AtomicBool::new(false);

/// Notes that memory worth giving back was freed (a localization's buffers): the next
/// [`release_if_freed`] gives it back.
pub fn note_freed() {
    FREED.store(true, Ordering::Relaxed);
}

/// [`release_freed_memory`] if [`note_freed`] was called since the last time; whether it did.
/// The accept loop calls it every few seconds.
pub fn release_if_freed() -> bool {
    let freed = FREED.swap(false, Ordering::Relaxed);
    if freed {
        release_freed_memory();
    }
    freed
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn releases_once_per_note() {
        note_freed();
        assert!(release_if_freed());
        assert!(!release_if_freed());
        note_freed();
        note_freed();
        assert!(release_if_freed());
        assert!(!release_if_freed());
    }
}
