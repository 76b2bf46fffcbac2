//! Two-way fork-join for the split update ([`crate::Agent::update`] at two or more threads):
//! the caller runs one closure while one persistent helper thread runs the other, each with
//! single-threaded kernels inside.
//!
//! Why not `rayon::join`: called from outside the pool it costs three wake-ups per join (a
//! worker, its thief, the caller), and a persistent thread keeps its per-thread activation
//! buffers (`nn::take_buf`) warm, which threads spawned per join would re-fault. Waits spin
//! for a short while (partner threads finish within microseconds of each other on an idle
//! machine) and then park, so a loaded machine does not burn its share spinning.

use std::any::Any;
use std::cell::Cell;
use std::panic::{AssertUnwindSafe, catch_unwind, resume_unwind};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, OnceLock};
use std::thread::Thread;
use std::time::{Duration, Instant};

thread_local! {
    static SERIAL: Cell<bool> = const { Cell::new(false) };
}

/// How long a wait spins before parking.
const SPIN: Duration = Duration::from_micros(50);

/// Threads a kernel may use from the calling thread: 1 inside a part of [`join`] (its
/// sibling part has the other core; nested gemm/rayon hand-offs would only add waiting),
/// else [`crate::threads`].
pub(crate) fn kernel_threads() -> usize {
    if SERIAL.with(Cell::get) {
        1
    } else {
        crate::threads()
    }
}

type Job = Box<dyn FnOnce() + Send + 'static>;

struct Helper {
    thread: Thread,
    job: Mutex<Option<Job>>,
    posted: AtomicU64,
    finished: AtomicU64,
    /// The caller waiting for `finished`, to unpark.
    waiter: Mutex<Option<Thread>>,
    panic: Mutex<Option<Box<dyn Any + Send>>>,
    /// One caller at a time; a concurrent or nested caller runs both parts itself.
    busy: Mutex<()>,
}

fn helper() -> &'static Helper {
    static H: OnceLock<&'static Helper> = OnceLock::new();
    H.get_or_init(|| {
        let (tx, rx) = std::sync::mpsc::channel::<&'static Helper>();
        let t = std::thread::Builder::new()
            .name("agents-pair".into())
            .spawn(move || {
                SERIAL.with(|s| s.set(true));
                let Ok(h) = rx.recv() else { return };
                let mut seen = 0u64;
                loop {
                    wait_until(|| h.posted.load(Ordering::Acquire) != seen);
                    seen = h.posted.load(Ordering::Acquire);
                    let job = h.job.lock().map(|mut j| j.take()).unwrap_or(None);
                    if let Some(job) = job
                        && let Err(p) = catch_unwind(AssertUnwindSafe(job))
                        && let Ok(mut slot) = h.panic.lock()
                    {
                        *slot = Some(p);
                    }
                    h.finished.store(seen, Ordering::Release);
                    if let Some(w) = h.waiter.lock().ok().and_then(|w| w.clone()) {
                        w.unpark();
                    }
                }
            })
            .expect("spawning the agents helper thread");
        let h: &'static Helper = Box::leak(Box::new(Helper {
            thread: t.thread().clone(),
            job: Mutex::new(None),
            posted: AtomicU64::new(0),
            finished: AtomicU64::new(0),
            waiter: Mutex::new(None),
            panic: Mutex::new(None),
            busy: Mutex::new(()),
        }));
        let _ = tx.send(h);
        h
    })
}

/// Spins for [`SPIN`], then parks until `done()` (unpark tokens make a wake-up between the
/// check and `park` harmless).
fn wait_until(done: impl Fn() -> bool) {
    let start = Instant::now();
    let mut i = 0u32;
    while !done() {
        i = i.wrapping_add(1);
        if i.is_multiple_of(64) && start.elapsed() > SPIN {
            while !done() {
                std::thread::park();
            }
            return;
        }
        std::hint::spin_loop();
    }
}

fn serial<R>(f: impl FnOnce() -> R) -> R {
    struct Restore(bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            SERIAL.with(|s| s.set(self.0));
        }
    }
    let _restore = Restore(SERIAL.with(|s| s.replace(true)));
    f()
}

/// Runs `a` on the calling thread and `b` on the helper thread, both with single-threaded
/// kernels, and returns both results. A panic in either part is resumed here after both
/// finished.
pub(crate) fn join<A, B, RA, RB>(a: A, b: B) -> (RA, RB)
where
    A: FnOnce() -> RA + Send,
    B: FnOnce() -> RB + Send,
    RA: Send,
    RB: Send,
{
    let h = helper();
    let Ok(_busy) = h.busy.try_lock() else {
        return serial(|| (a(), b()));
    };
    let mut rb: Option<RB> = None;
    let slot = &mut rb;
    let job: Box<dyn FnOnce() + Send + '_> = Box::new(move || *slot = Some(b()));
    // SAFETY: the job borrows `rb` and what `b` captures; `Finish` below waits (even while
    // unwinding) until the helper has run and dropped it, so no borrow outlives this call.
    let job: Job = unsafe { std::mem::transmute::<Box<dyn FnOnce() + Send + '_>, Job>(job) };
    if let Ok(mut w) = h.waiter.lock() {
        *w = Some(std::thread::current());
    }
    if let Ok(mut j) = h.job.lock() {
        *j = Some(job);
    }
    let ticket = h.posted.fetch_add(1, Ordering::AcqRel) + 1;
    h.thread.unpark();

    struct Finish(&'static Helper, u64);
    impl Drop for Finish {
        fn drop(&mut self) {
            wait_until(|| self.0.finished.load(Ordering::Acquire) >= self.1);
        }
    }
    let mut finish = Finish(h, ticket);
    let ra = catch_unwind(AssertUnwindSafe(|| serial(a)));
    // Part `a` is done and the helper has not even taken `b` (descheduled on a loaded
    // machine: waiting for it cost ~10x an update): run `b` here. The helper finds the slot
    // empty and only marks the ticket finished.
    let stolen = h.job.lock().ok().and_then(|mut j| j.take());
    let mut pb = None;
    if let Some(job) = stolen {
        pb = catch_unwind(AssertUnwindSafe(|| serial(job))).err();
        finish.1 = 0; // nothing of ours is left with the helper
    }
    drop(finish);
    let pb = pb.or_else(|| h.panic.lock().ok().and_then(|mut p| p.take()));
    match (ra, pb) {
        (Err(p), _) | (Ok(_), Some(p)) => resume_unwind(p),
        (Ok(ra), None) => (ra, rb.expect("helper ran the job")),
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn join_runs_both_parts_and_propagates_panics() {
        let v = [1, 2, 3];
        for _ in 0..100 {
            let (a, b) = super::join(|| v.iter().sum::<i32>(), || v.len());
            assert_eq!((a, b), (6, 3));
        }
        let r = std::panic::catch_unwind(|| super::join(|| 1, || -> i32 { panic!("b failed") }));
        assert!(r.is_err());
        // Still usable afterwards, and nested joins run serially instead of deadlocking.
        let (a, (b, c)) = super::join(|| 1, || super::join(|| 2, || 3));
        assert_eq!((a, b, c), (1, 2, 3));
    }

    /// Whether the helper or the caller ran part `b` (the caller takes it back when the
    /// helper has not started), every part runs exactly once, also with callers on several
    /// threads (one joins, the others run both parts themselves).
    #[test]
    fn every_part_runs_once_whoever_runs_it() {
        use std::sync::atomic::{AtomicUsize, Ordering};
        let (na, nb) = (AtomicUsize::new(0), AtomicUsize::new(0));
        std::thread::scope(|sc| {
            for _ in 0..4 {
                sc.spawn(|| {
                    for i in 0..500u64 {
                        let (x, y) = super::join(
                            || {
                                na.fetch_add(1, Ordering::Relaxed);
                                i * 2
                            },
                            || {
                                nb.fetch_add(1, Ordering::Relaxed);
                                i + 1
                            },
                        );
                        assert_eq!((x, y), (i * 2, i + 1));
                    }
                });
            }
        });
        assert_eq!(na.load(Ordering::Relaxed), 2000);
        assert_eq!(nb.load(Ordering::Relaxed), 2000);
        // A panic in a part the caller took back still reaches the caller.
        let r = std::panic::catch_unwind(|| super::join(|| 1, || -> i32 { panic!("b failed") }));
        assert!(r.is_err());
    }
}
