//! The threads that step a handle's envs, and the one unsafe part of the scheduling: handing
//! each thread distinct slots of one batch.

use crate::env::EnvError;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Mutex, PoisonError};

/// Batches smaller than this are stepped and reset on the server's own thread: handing a few
/// envs to the worker pool costs two thread wake-ups (tens of µs), more than their work.
pub(crate) const PARALLEL_MIN_ENVS: usize = 8;

/// The threads that step a handle's envs: the server's own thread and `threads − 1` pool
/// workers. The server's thread starts on the envs at once and the workers join as they wake,
/// taking one env at a time from a shared cursor, the costly ones (episode resets: a fresh
/// road's warm-up costs hundreds of steps) first: a step waits neither for a sleeping worker to
/// start (tens of µs on an idle VM) nor for one thread's late reset while another idles. Which
/// thread runs an env changes nothing: every env is independent, so the results are the same
/// for any thread count.
pub(crate) struct Workers {
    pool: rayon::ThreadPool,
    threads: usize,
}

impl Workers {
    pub(crate) fn new(threads: usize) -> Result<Self, rayon::ThreadPoolBuildError> {
        let threads = threads.max(1);
        let pool = rayon::ThreadPoolBuilder::new().num_threads((threads - 1).max(1)).build()?;
        Ok(Self { pool, threads })
    }

    /// Calls `f(index, slot, item)` exactly once for every slot, on `threads` threads when
    /// there are enough envs to share. The slots `costly` picks are handed out first, so that
    /// no thread is left with one at the end while the others idle; `order` is the reused
    /// buffer for that order. Returns the error of the lowest-indexed env that failed, if any
    /// (the other envs are still stepped).
    pub(super) fn for_each<S: Send, T: Send>(
        &self,
        slots: &mut [S],
        items: &mut [T],
        order: &mut Vec<u32>,
        costly: impl Fn(&S) -> bool,
        f: impl Fn(usize, &mut S, &mut T) -> Result<(), EnvError> + Sync,
    ) -> Result<(), EnvError> {
        assert_eq!(slots.len(), items.len());
        // Every index exactly once: the costly ones, then the others, each part in index order.
        order.clear();
        for pick in [true, false] {
            let part = slots.iter().enumerate().filter(|(_, s)| costly(s) == pick);
            order.extend(part.map(|(i, _)| i as u32));
        }
        let failed: Mutex<Option<(usize, EnvError)>> = Mutex::new(None);
        let run = |i: usize, slot: &mut S, item: &mut T| {
            if let Err(e) = f(i, slot, item) {
                let mut first = failed.lock().unwrap_or_else(PoisonError::into_inner);
                if first.as_ref().is_none_or(|(j, _)| i < *j) {
                    *first = Some((i, e));
                }
            }
        };
        if self.threads < 2 || slots.len() < PARALLEL_MIN_ENVS {
            for &i in order.iter() {
                let i = i as usize;
                run(i, &mut slots[i], &mut items[i]);
            }
        } else {
            let shared = Disjoint { slots: slots.as_mut_ptr(), items: items.as_mut_ptr() };
            let cursor = AtomicUsize::new(0);
            let order = &order[..];
            let drain = || loop {
                let Some(&i) = order.get(cursor.fetch_add(1, Ordering::Relaxed)) else { return };
                // SAFETY: `order` holds every index of `slots` (and `items`, as long) exactly
                // once, and each of its positions is taken by exactly one thread, so no two
                // threads ever hold the same slot or item; both outlive the scope.
                let (slot, item) = unsafe { shared.get(i as usize) };
                run(i as usize, slot, item);
            };
            self.pool.in_place_scope(|s| {
                for _ in 1..self.threads {
                    s.spawn(|_| drain());
                }
                drain();
            });
        }
        match failed.into_inner().unwrap_or_else(PoisonError::into_inner) {
            Some((_, e)) => Err(e),
            None => Ok(()),
        }
    }
}

/// The slots and items of one [`Workers::for_each`], shared by its threads, each of which takes
/// distinct indices.
struct Disjoint<S, T> {
    slots: *mut S,
    items: *mut T,
}

// SAFETY: the threads only reach the slots and items through `get`, with distinct indices.
unsafe impl<S: Send, T: Send> Sync for Disjoint<S, T> {}

impl<S, T> Disjoint<S, T> {
    /// # Safety
    /// `i` is in bounds, and no other reference to slot or item `i` is alive.
    #[allow(clippy::mut_from_ref)]
    unsafe fn get(&self, i: usize) -> (&mut S, &mut T) {
        unsafe { (&mut *self.slots.add(i), &mut *self.items.add(i)) }
    }
}
