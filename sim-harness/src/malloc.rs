//! The C allocator's two thresholds, fixed for the simulator's pattern of allocation.
//!
//! glibc's `malloc` serves a block of more than `M_MMAP_THRESHOLD` (128 KiB at first) with its
//! own mapping, returned to the kernel when freed, and smaller ones from its heap. By default
//! the threshold is dynamic: freeing a mapped block raises it to that block's size (up to
//! 32 MiB), and the trim threshold to twice that. A run frees large blocks all the time (the
//! scoring's query blocks and similarity products, an unknown buffer outgrowing its storage),
//! so after the first few the threshold sits at megabytes, those blocks land in the heap
//! between long-lived gallery storage, and the holes they leave stay resident. A fixed
//! threshold keeps the large ones mapped. Measured on 2026-12-20 (20-minute in-process runs,
//! seed 1; `docs/notebook.md`, "Time and memory of a run"): 8 robots x 50 people peaked at 382
//! MiB of RSS with the dynamic thresholds and 335 MiB with these, 4 x 25 at 98 and 87 MiB,
//! 16 x 100 at 1,011 and 1,001 MiB, every report field the same and the wall times within their
//! noise. The price is page faults: a block given back is faulted in again when it is next
//! allocated (8 x 50: 0.2 s more of the kernel's time, 16 x 100: 0.6-1.0 s in a run of 30 s). A
//! threshold of 1 MiB gave 330 MiB for 8 x 50 at twice that cost; 8 MiB is the knee.
//! The trim threshold of 8 MiB (not 128 KiB) keeps the heap's top from being given back and
//! faulted in again at every step.
//!
//! Arenas: glibc gives each thread that allocates an arena of its own, whose freed memory stays
//! with it.
//! - A lone run on two threads (`run --threads`: the world's thread, the scoring's) peaked at
//!   299,440 KiB for 8 robots x 50 people against 278,148 on one; with one arena, 281,976 KiB
//!   (2026-12-21, seed 1, 10 m; every report field the same). Its threads allocate little and
//!   seldom at once (the world's frames, the scoring's buffers), so it keeps one arena.
//! - A grid's jobs each run a whole simulation and allocate all the time. Sharing one arena,
//!   they queue on its lock: the paper grid at 300 s, 2 jobs, took 22.7 s (37.9 s of CPU)
//!   against 17.2 s (33.4 s) with an arena per job, the outputs identical (2026-12-21,
//!   interleaved). So the grid commands ask for one arena per job ([`crate::cli::Cli::arenas`]).
//!
//! `libc::mallopt` is a foreign function, so this is one of the workspace's two `unsafe` blocks
//! (the other sets zenoh's thread pools: `fleet::zenoh_threads`).

/// Mapped blocks from this size up (the galleries' own storage stays in the heap; the
/// scoring's blocks, tens of megabytes, are mapped).
pub const MMAP_THRESHOLD_BYTES: i32 = 8 << 20;
/// Free heap top kept before it is returned.
pub const TRIM_THRESHOLD_BYTES: i32 = 8 << 20;

/// Fix both thresholds and the number of arenas (at least 1); false if the allocator refused
/// any (an allocator other than glibc's ignores them: nothing changes but the memory figures).
/// Called once, in `main`, before any thread starts.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
pub fn fix_thresholds(arenas: usize) -> bool {
    let arenas = i32::try_from(arenas.max(1)).unwrap_or(i32::MAX);
    #[allow(unsafe_code)]
    // SAFETY: `mallopt` only sets three of the allocator's parameters (under its own lock); it
    // takes no pointers and is sound to call at any time, from any thread.
    let (mmap, trim, arena_max) = unsafe {
        (
            libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES),
            libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES),
            libc::mallopt(libc::M_ARENA_MAX, arenas),
        )
    };
    mmap == 1 && trim == 1 && arena_max == 1
}

/// Elsewhere there is nothing to fix.
#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
pub fn fix_thresholds(_arenas: usize) -> bool {
    true
}

#[cfg(test)]
mod tests {
    /// glibc takes every value (`mallopt` returns 1 for each).
    #[test]
    fn the_thresholds_are_taken() {
        assert!(super::fix_thresholds(1) && super::fix_thresholds(2));
    }
}
