//! The threads that step a handle's envs, and the one unsafe part of the scheduling: handing
//! each thread distinct slots of one batch.

use super::sched::{self, JobCpu};
use crate::env::EnvError;
use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};

/// Batches smaller than this are stepped and reset on the job's own thread: handing a few
/// envs to helpers costs two thread wake-ups (tens of µs), more than their work.
pub(crate) const PARALLEL_MIN_ENVS: usize = 8;

/// The threads that step a handle's envs: the job's own thread and up to `threads − 1`
/// helpers from a pool. The job's thread starts on the envs at once and the helpers join as
/// they wake, taking one env at a time from a shared cursor, the costly ones (episode resets: a
/// fresh road's warm-up costs hundreds of steps) first. Under the server's scheduler
/// (`sched.rs`) a helper computes only in a CPU slot of its job's client, and gives up once the
/// job's thread finished the envs; a helper that never started is not waited for. Which
/// thread runs an env changes nothing: every env is independent, so the results are the same
/// for any thread count.
pub(crate) struct Workers {
    pool: rayon::ThreadPool,
    threads: usize,
}

impl Workers {
    pub(crate) fn new(threads: usize) -> Result<Self, rayon::ThreadPoolBuildError> {
        let threads = threads.max(1);
        // More pool threads than helpers one request uses: a helper parked in its client's
        // turn (server::sched) keeps its thread, and other requests' helpers need others.
        let pool = rayon::ThreadPoolBuilder::new().num_threads(4 * threads).build()?;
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
                // threads ever hold the same slot or item; both outlive every helper's use
                // of them (`Help::close`).
                let (slot, item) = unsafe { shared.get(i as usize) };
                run(i as usize, slot, item);
            };
            let help = Arc::new(Help::default());
            let job = JobCpu::current();
            let task: &(dyn Fn() + Sync) = &drain;
            // SAFETY: the lifetime is erased only for the helpers, which call `task` between
            // `Help::enter` and `Help::leave`; `Help::close` below returns only once no helper
            // is inside and none can enter any more, before anything `task` borrows is gone.
            let task: &'static (dyn Fn() + Sync) = unsafe { std::mem::transmute(task) };
            for _ in 1..self.threads {
                let (help, job) = (help.clone(), job.clone());
                self.pool.spawn(move || help.run(task, job));
            }
            // Helpers that never started are not waited for (their pool threads may all be
            // parked in other clients' turns): the caller's thread alone completes the envs.
            let mine = catch_unwind(AssertUnwindSafe(drain));
            help.close(job.as_ref());
            if let Err(p) = mine {
                resume_unwind(p);
            }
            let panicked = lock(&help.state).panic.take();
            if let Some(p) = panicked {
                resume_unwind(p);
            }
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

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

#[derive(Default)]
struct HelpState {
    closed: bool,
    inside: usize,
    panic: Option<Box<dyn std::any::Any + Send>>,
}

/// The helpers of one [`Workers::for_each`]: they may start late or never; the call waits
/// only for those that entered.
#[derive(Default)]
struct Help {
    state: Mutex<HelpState>,
    left: Condvar,
}

impl Help {
    fn run(&self, task: &(dyn Fn() + Sync), job: Option<JobCpu>) {
        {
            let mut s = lock(&self.state);
            if s.closed {
                return;
            }
            s.inside += 1;
        }
        // Under the scheduler a helper computes in its client's turns, like the caller; it
        // gives up waiting for one once the caller finished the envs.
        let turn = match &job {
            Some(j) => match j.turn(&|| lock(&self.state).closed) {
                Some(t) => Some(t),
                None => return self.leave(None),
            },
            None => None,
        };
        let result = catch_unwind(AssertUnwindSafe(task));
        drop(turn);
        self.leave(result.err());
    }

    fn leave(&self, panic: Option<Box<dyn std::any::Any + Send>>) {
        let mut s = lock(&self.state);
        s.inside -= 1;
        if panic.is_some() && s.panic.is_none() {
            s.panic = panic;
        }
        drop(s);
        self.left.notify_all();
    }

    /// Lets no more helpers in and waits (without a CPU slot) for those inside.
    fn close(&self, job: Option<&JobCpu>) {
        lock(&self.state).closed = true;
        if let Some(j) = job {
            j.wake_waiters();
        }
        if lock(&self.state).inside == 0 {
            return;
        }
        sched::blocking(|| {
            let mut s = lock(&self.state);
            while s.inside > 0 {
                s = self.left.wait(s).unwrap_or_else(PoisonError::into_inner);
            }
        });
    }
}
