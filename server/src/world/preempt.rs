//! Preemption points: where a long computation (an env's world steps, a road's free-flow
//! profile, a frame's rows) offers the thread it runs on back to a scheduler.
//!
//! The computation counts its work with [`tick`]; every [`EVERY`] units (some 100–200 µs of
//! one core) the hook installed on the current thread, if any, is called, and may block the
//! thread until it is that thread's turn again (the server's fair sharing of its cores,
//! `server::sched`). Without a hook (everything outside the server) a tick only counts. Ticks
//! change nothing of what is computed.

use std::cell::{Cell, RefCell};

/// Units between two calls of the hook.
pub const EVERY: u64 = 4096;

/// What the server's scheduler does at a preemption point of one of its threads.
pub trait Preempt {
    /// Called at a preemption point; may block until the thread may go on.
    fn point(&self);
}

thread_local! {
    static UNITS: Cell<u64> = const { Cell::new(0) };
    static HOOK: RefCell<Option<Box<dyn Preempt>>> = const { RefCell::new(None) };
}

/// Counts `units` of work done on this thread; calls the hook every [`EVERY`] units.
#[inline]
pub fn tick(units: u64) {
    let due = UNITS.with(|u| {
        let v = u.get().saturating_add(units);
        let due = v >= EVERY;
        u.set(if due { 0 } else { v });
        due
    });
    if due {
        point();
    }
}

#[cold]
fn point() {
    HOOK.with(|h| {
        if let Some(p) = h.borrow().as_ref() {
            p.point();
        }
    });
}

/// Installs `hook` on the current thread (`None` removes it); returns the one it replaces.
pub fn install(hook: Option<Box<dyn Preempt>>) -> Option<Box<dyn Preempt>> {
    HOOK.with(|h| std::mem::replace(&mut *h.borrow_mut(), hook))
}
