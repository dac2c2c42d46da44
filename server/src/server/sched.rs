//! Fair sharing of the server's cores between clients (docs/protocol.md §1.3).
//!
//! Every env job (a `make`, `reset`, `step` or `render`) runs on a thread of its own from a
//! pool of runners, never on the serving loop. What runs is governed by `threads` **CPU
//! slots**: a thread computes only while it holds one (a job's runner, and the helpers that
//! share its envs). The slots go to the client that has used the least CPU lately: each client
//! (its identity, `ClientKey`) has a *service*, the slot time its threads held, decaying with a
//! time constant of [`TAU`]. A thread that holds a slot offers it at every preemption point of
//! its work (`world::preempt`, every few hundred µs of work, or one world step of the
//! dearest admitted scenario), and hands it over when a waiting thread's client has used at
//! least [`MARGIN`] less than its own. So a client that asks for less than its fair share of
//! the cores (`threads` / active clients) gets a slot within one preemption point, whatever
//! the others run; clients that all ask for more share the cores equally, in turns of about
//! `MARGIN`. Which thread computes what, and when, changes no result (every env is
//! independent).

use crate::world::preempt::{self, Preempt};
use std::cell::{Cell, RefCell};
use std::collections::{HashMap, VecDeque};
use std::rc::Rc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::time::{Duration, Instant};

/// The decay of a client's service: CPU held this long ago counts `1/e` as much as now.
pub(crate) const TAU: Duration = Duration::from_secs(1);

/// How much less service a waiting client must have for a holder to hand its slot over: the
/// length of a turn between clients that all want more than their share.
pub(crate) const MARGIN: Duration = Duration::from_millis(2);

/// Most jobs running at once (each on a runner thread of its own); later ones start in
/// arrival order as runners free up.
pub(crate) const MAX_RUNNERS: usize = 256;

/// Who a job's CPU time is charged to: a client identity (the CURVE key or authenticated user
/// a connection proved), else the connection itself.
pub(crate) type ClientKey = Arc<[u8]>;

/// A client's recent use of the slots, in seconds of slot time, decayed by [`TAU`].
struct Service {
    value: f64,
    at: Instant,
    /// Threads of this client holding or waiting for a slot.
    active: usize,
}

impl Service {
    fn now(&self, now: Instant) -> f64 {
        let dt = now.saturating_duration_since(self.at).as_secs_f64();
        self.value * (-dt / TAU.as_secs_f64()).exp()
    }

    fn add(&mut self, now: Instant, held: Duration) {
        self.value = self.now(now) + held.as_secs_f64();
        self.at = now;
    }
}

struct Waiter {
    ticket: u64,
    client: ClientKey,
}

struct Slots {
    free: usize,
    waiters: Vec<Waiter>,
    /// Tickets handed a slot that have not taken it yet.
    granted: Vec<u64>,
    clients: HashMap<ClientKey, Service>,
    next_ticket: u64,
}

/// The CPU slots and the service of every client.
pub(crate) struct Cpu {
    slots: Mutex<Slots>,
    changed: Condvar,
    /// Some thread waits for a slot (read without the lock at every preemption point).
    contended: AtomicBool,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Slots {
    fn service(&mut self, client: &ClientKey, now: Instant) -> f64 {
        self.clients.get(client).map_or(0.0, |s| s.now(now))
    }

    fn activate(&mut self, client: &ClientKey) {
        let now = Instant::now();
        self.clients.entry(client.clone()).or_insert(Service { value: 0.0, at: now, active: 0 }).active += 1;
    }

    fn deactivate(&mut self, client: &ClientKey) {
        if let Some(s) = self.clients.get_mut(client) {
            s.active = s.active.saturating_sub(1);
        }
        // Clients long idle are forgotten (their service has decayed to nothing).
        if self.clients.len() > 1024 {
            let now = Instant::now();
            self.clients.retain(|_, s| s.active > 0 || s.now(now) > 1e-4);
        }
    }

    /// The waiter whose client has the least service (the earliest among equals).
    fn least(&mut self, now: Instant) -> Option<(usize, f64)> {
        let mut best: Option<(usize, f64)> = None;
        for i in 0..self.waiters.len() {
            let client = self.waiters[i].client.clone();
            let s = self.service(&client, now);
            if best.is_none_or(|(_, b)| s < b) {
                best = Some((i, s));
            }
        }
        best
    }

    /// Gives a slot that a thread leaves to the neediest waiter, or frees it.
    fn hand_over(&mut self, now: Instant) {
        match self.least(now) {
            Some((i, _)) => {
                let w = self.waiters.swap_remove(i);
                self.granted.push(w.ticket);
            }
            None => self.free += 1,
        }
    }
}

impl Cpu {
    pub(crate) fn new(threads: usize) -> Arc<Self> {
        Arc::new(Self {
            slots: Mutex::new(Slots {
                free: threads.max(1),
                waiters: Vec::new(),
                granted: Vec::new(),
                clients: HashMap::new(),
                next_ticket: 0,
            }),
            changed: Condvar::new(),
            contended: AtomicBool::new(false),
        })
    }

    /// Queues for a slot for `client`; returns its ticket, or `None` when a slot was free and
    /// is now taken.
    fn enqueue(&self, s: &mut Slots, client: &ClientKey) -> Option<u64> {
        if s.free > 0 && s.waiters.is_empty() {
            s.free -= 1;
            return None;
        }
        let ticket = s.next_ticket;
        s.next_ticket += 1;
        s.waiters.push(Waiter { ticket, client: client.clone() });
        self.contended.store(true, Ordering::Relaxed);
        Some(ticket)
    }

    /// Waits for `ticket`'s slot; gives up (and returns false) once `cancel` says so.
    fn wait<'a>(
        &self,
        mut s: MutexGuard<'a, Slots>,
        ticket: u64,
        cancel: &dyn Fn() -> bool,
    ) -> (MutexGuard<'a, Slots>, bool) {
        loop {
            if let Some(i) = s.granted.iter().position(|&t| t == ticket) {
                s.granted.swap_remove(i);
                self.contended.store(!s.waiters.is_empty(), Ordering::Relaxed);
                return (s, true);
            }
            if cancel() {
                if let Some(i) = s.waiters.iter().position(|w| w.ticket == ticket) {
                    s.waiters.swap_remove(i);
                    self.contended.store(!s.waiters.is_empty(), Ordering::Relaxed);
                    return (s, false);
                }
                // Granted meanwhile: taken above on the next turn of the loop.
                continue;
            }
            s = self.changed.wait(s).unwrap_or_else(PoisonError::into_inner);
        }
    }

    /// Takes a slot for `client`, waiting for its turn; false when `cancel` said so first.
    fn acquire(&self, client: &ClientKey, cancel: &dyn Fn() -> bool) -> bool {
        let mut s = lock(&self.slots);
        s.activate(client);
        let Some(ticket) = self.enqueue(&mut s, client) else { return true };
        let (mut s, got) = self.wait(s, ticket, cancel);
        if !got {
            s.deactivate(client);
        }
        got
    }

    /// Leaves a slot held for `held`.
    fn release(&self, client: &ClientKey, held: Duration) {
        let now = Instant::now();
        let mut s = lock(&self.slots);
        if let Some(c) = s.clients.get_mut(client) {
            c.add(now, held);
        }
        s.deactivate(client);
        s.hand_over(now);
        self.contended.store(!s.waiters.is_empty(), Ordering::Relaxed);
        drop(s);
        self.changed.notify_all();
    }

    /// At a preemption point of a thread that has held a slot for `client` since `since`:
    /// hands the slot over and waits for the next turn when a waiting client has used at least
    /// [`MARGIN`] less. Returns when the slot was last taken.
    fn point(&self, client: &ClientKey, since: Instant) -> Instant {
        if !self.contended.load(Ordering::Relaxed) {
            return since;
        }
        let now = Instant::now();
        let mut s = lock(&self.slots);
        let mine = s.service(client, now) + now.saturating_duration_since(since).as_secs_f64();
        let Some((_, least)) = s.least(now) else { return since };
        if least + MARGIN.as_secs_f64() >= mine {
            return since;
        }
        if let Some(c) = s.clients.get_mut(client) {
            c.add(now, now.saturating_duration_since(since));
        }
        s.hand_over(now);
        let Some(ticket) = self.enqueue(&mut s, client) else { return now };
        self.changed.notify_all();
        let (_s, _) = self.wait(s, ticket, &|| false);
        Instant::now()
    }
}

/// The slot a thread holds for a client while it computes: installed as the thread's
/// preemption hook, left when dropped.
pub(crate) struct Turn {
    cpu: Arc<Cpu>,
    client: ClientKey,
    /// When the slot was last taken (after a hand-over at a preemption point, not at first).
    since: Rc<Cell<Instant>>,
    /// The hook and job this turn replaced (none on a runner or helper thread).
    outer: Option<Box<dyn Preempt>>,
    outer_job: Option<(JobCpu, Rc<Cell<Instant>>)>,
}

/// The hook a [`Turn`] installs: its thread offers its slot at every preemption point.
struct Hook {
    cpu: Arc<Cpu>,
    client: ClientKey,
    since: Rc<Cell<Instant>>,
}

impl Preempt for Hook {
    fn point(&self) {
        self.since.set(self.cpu.point(&self.client, self.since.get()));
    }
}

/// The client and CPU of the job the current thread works for (helpers take slots for it).
#[derive(Clone)]
pub(crate) struct JobCpu {
    cpu: Arc<Cpu>,
    client: ClientKey,
}

thread_local! {
    /// The job this thread holds a slot for, and when it last took it.
    static CURRENT: RefCell<Option<(JobCpu, Rc<Cell<Instant>>)>> = const { RefCell::new(None) };
}

impl JobCpu {
    /// The job the current thread computes for, if it runs under a scheduler.
    pub(crate) fn current() -> Option<JobCpu> {
        CURRENT.with(|c| c.borrow().as_ref().map(|(j, _)| j.clone()))
    }

    /// Wakes the threads waiting for a slot, so that they look at their `cancel` again.
    pub(crate) fn wake_waiters(&self) {
        drop(lock(&self.cpu.slots));
        self.cpu.changed.notify_all();
    }

    /// Takes a slot for this job's client on the current thread, waiting for its turn (or
    /// giving up once `cancel` says so).
    pub(crate) fn turn(&self, cancel: &dyn Fn() -> bool) -> Option<Turn> {
        if !self.cpu.acquire(&self.client, cancel) {
            return None;
        }
        let since = Rc::new(Cell::new(Instant::now()));
        let hook = Hook { cpu: self.cpu.clone(), client: self.client.clone(), since: since.clone() };
        let outer = preempt::install(Some(Box::new(hook)));
        let outer_job = CURRENT.with(|c| c.borrow_mut().replace((self.clone(), since.clone())));
        Some(Turn { cpu: self.cpu.clone(), client: self.client.clone(), since, outer, outer_job })
    }
}

impl Drop for Turn {
    fn drop(&mut self) {
        preempt::install(self.outer.take());
        CURRENT.with(|c| *c.borrow_mut() = self.outer_job.take());
        self.cpu.release(&self.client, self.since.get().elapsed());
    }
}

/// Runs `wait` (which computes nothing: it waits for other threads) without the slot the
/// current thread holds, if it holds one, and takes a slot again afterwards.
pub(crate) fn blocking<R>(wait: impl FnOnce() -> R) -> R {
    let Some((job, since)) = CURRENT.with(|c| c.borrow().clone()) else { return wait() };
    job.cpu.release(&job.client, since.get().elapsed());
    let r = wait();
    job.cpu.acquire(&job.client, &|| false);
    since.set(Instant::now());
    r
}

/// Queued jobs, waiting for a runner.
struct Queue<J> {
    tasks: VecDeque<(ClientKey, J)>,
    idle: usize,
    runners: usize,
    stop: bool,
}

type Shared<J> = Arc<(Mutex<Queue<J>>, Condvar)>;

/// The runner threads and the CPU slots they share; `run` does a job (on a runner thread,
/// holding one of its client's slots).
pub(crate) struct Sched<J: Send + 'static> {
    cpu: Arc<Cpu>,
    queue: Shared<J>,
    run: Arc<dyn Fn(J) + Send + Sync>,
}

impl<J: Send + 'static> Sched<J> {
    pub(crate) fn new(threads: usize, run: Arc<dyn Fn(J) + Send + Sync>) -> Self {
        let queue = Queue { tasks: VecDeque::new(), idle: 0, runners: 0, stop: false };
        Self { cpu: Cpu::new(threads), queue: Arc::new((Mutex::new(queue), Condvar::new())), run }
    }

    /// Runs `job` for `client` on a runner thread, in its client's turns of the cores.
    pub(crate) fn submit(&self, client: ClientKey, job: J) -> std::io::Result<()> {
        let (m, cv) = &*self.queue;
        let mut q = lock(m);
        q.tasks.push_back((client, job));
        // Every queued task needs a runner of its own: an idle runner that was notified but
        // has not woken yet still counts as idle, with the earlier task still queued for it.
        if q.tasks.len() > q.idle && q.runners < MAX_RUNNERS {
            q.runners += 1;
            let (queue, cpu, run) = (self.queue.clone(), self.cpu.clone(), self.run.clone());
            let spawned =
                std::thread::Builder::new().name("job".into()).spawn(move || runner(&queue, &cpu, &*run));
            if let Err(e) = spawned {
                q.runners -= 1;
                if q.runners == 0 {
                    q.tasks.pop_back();
                    return Err(e);
                }
            }
        }
        drop(q);
        cv.notify_one();
        Ok(())
    }
}

impl<J: Send + 'static> Drop for Sched<J> {
    fn drop(&mut self) {
        let (m, cv) = &*self.queue;
        lock(m).stop = true;
        cv.notify_all();
    }
}

/// A runner: takes the next job, waits for its client's turn, runs it.
fn runner<J>(queue: &(Mutex<Queue<J>>, Condvar), cpu: &Arc<Cpu>, run: &(dyn Fn(J) + Send + Sync)) {
    let (m, cv) = queue;
    loop {
        let (client, job) = {
            let mut q = lock(m);
            loop {
                if q.stop {
                    return;
                }
                if let Some(t) = q.tasks.pop_front() {
                    break t;
                }
                q.idle += 1;
                q = cv.wait(q).unwrap_or_else(PoisonError::into_inner);
                q.idle -= 1;
            }
        };
        let turn = JobCpu { cpu: cpu.clone(), client }.turn(&|| false);
        run(job);
        drop(turn);
    }
}

/// Wakes the serving loop when a job is done: an eventfd it polls beside its socket.
pub(crate) struct Wake(std::os::fd::OwnedFd);

impl Wake {
    pub(crate) fn new() -> std::io::Result<Self> {
        // SAFETY: eventfd takes no pointers; a valid descriptor is owned from here on.
        let fd = unsafe { libc::eventfd(0, libc::EFD_NONBLOCK | libc::EFD_CLOEXEC) };
        if fd < 0 {
            return Err(std::io::Error::last_os_error());
        }
        use std::os::fd::FromRawFd;
        // SAFETY: `fd` was just opened and nothing else owns it.
        Ok(Self(unsafe { std::os::fd::OwnedFd::from_raw_fd(fd) }))
    }

    /// The descriptor to poll (readable once [`Wake::notify`] was called).
    pub(crate) fn fd(&self) -> std::os::fd::RawFd {
        use std::os::fd::AsRawFd;
        self.0.as_raw_fd()
    }

    pub(crate) fn notify(&self) {
        let one: u64 = 1;
        // SAFETY: writes 8 bytes from a live u64; a full counter (EAGAIN) is already readable.
        let _ = unsafe { libc::write(self.fd(), (&one as *const u64).cast(), 8) };
    }

    /// Clears the readiness.
    pub(crate) fn clear(&self) {
        let mut n: u64 = 0;
        // SAFETY: reads at most 8 bytes into a live u64.
        let _ = unsafe { libc::read(self.fd(), (&mut n as *mut u64).cast(), 8) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::mpsc;

    /// Two jobs submitted back to back while one runner is idle run at once: the second does
    /// not wait in the queue for the first to end (it did when the idle runner, notified but
    /// not yet awake, was counted as free for both).
    #[test]
    fn a_job_submitted_beside_another_gets_a_runner_of_its_own() {
        let (first_saw_second, report) = mpsc::channel::<bool>();
        let (second_ran, wait_second) = mpsc::channel::<()>();
        let wait_second = Mutex::new(wait_second);
        let run = Arc::new(move |job: u32| match job {
            0 => {}
            1 => {
                let seen = lock(&wait_second).recv_timeout(Duration::from_secs(5)).is_ok();
                first_saw_second.send(seen).unwrap();
            }
            _ => second_ran.send(()).unwrap(),
        });
        let sched = Sched::new(2, run);
        // One runner, idle after a first job.
        sched.submit(ClientKey::from(&b"a"[..]), 0).unwrap();
        let deadline = Instant::now() + Duration::from_secs(5);
        while lock(&sched.queue.0).idle != 1 {
            assert!(Instant::now() < deadline, "the first runner never went idle");
            std::thread::sleep(Duration::from_millis(1));
        }
        sched.submit(ClientKey::from(&b"a"[..]), 1).unwrap();
        sched.submit(ClientKey::from(&b"b"[..]), 2).unwrap();
        assert!(report.recv_timeout(Duration::from_secs(10)).unwrap(), "the second job waited for the first");
    }
}
