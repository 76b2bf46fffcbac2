//! The service type of every gains process: iceoryx2's `ipc::Service` with one change, the
//! event (the wake-up of a blocked role) on a futex word in the event's shared memory
//! instead of a unix datagram socket. A wake-up is the control loop's most frequent cost
//! (three per lockstep step), and the socket path goes through the network stack on both
//! ends (docs/experiments/2026-12-13-futex-wakeups.md: the round trip between two processes
//! on one core 12.7-14.8 -> 6.1-6.2 us).
//! iceoryx2's own semaphore event is no alternative: its timed wait polls (spin, then
//! sleeps) instead of blocking. No role waits on several listeners at once (a `WaitSet`
//! needs a file descriptor, which a futex has not).

use core::fmt::Debug;
use core::mem::MaybeUninit;
use core::ptr::NonNull;
use core::sync::atomic::{AtomicU32, Ordering};
use core::time::Duration;
use iceoryx2::service::internal::ServiceInternal;
use iceoryx2_bb_elementary_traits::testing::abandonable::Abandonable;
use iceoryx2_bb_elementary_traits::zero_copy_send::ZeroCopySend;
use iceoryx2_bb_lock_free::mpmc::counting_bit_set::RelocatableCountingBitSet;
use iceoryx2_cal::shm_allocator::bump_allocator::BumpAllocator;
use iceoryx2_cal::shm_allocator::pool_allocator::PoolAllocator;
use iceoryx2_cal::*;

#[derive(Debug, Clone)]
pub struct Ipc {}

impl iceoryx2::service::Service for Ipc {
    type StaticStorage = static_storage::recommended::Ipc;
    type ConfigSerializer = serialize::recommended::Recommended;
    type PersistentDynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::recommended::PersistentIpc<T>;
    type Bag = bag::recommended::Recommended;
    type DynamicStorage<T: Debug + Send + Sync + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<T>;
    type ServiceNameHasher = hash::recommended::Recommended;
    type SharedMemory = shared_memory::recommended::Ipc<PoolAllocator>;
    type ResizableSharedMemory = resizable_shared_memory::recommended::Ipc<PoolAllocator>;
    type Connection = zero_copy_connection::recommended::Ipc;
    type Event = FutexEvent;
    type Monitoring = monitoring::recommended::Ipc;
    type Reactor = reactor::recommended::Ipc;
    type ArcThreadSafetyPolicy<T: Send + Debug + Abandonable> =
        arc_sync_policy::single_threaded::SingleThreaded<T>;
    type BlackboardMgmt<KeyType: Send + Sync + Debug + ZeroCopySend + 'static> =
        dynamic_storage::recommended::Ipc<KeyType>;
    type BlackboardPayload = shared_memory::recommended::Ipc<BumpAllocator>;
    type UniqueId = iceoryx2::unique_id_generator::unique_system_id::UniqueSystemId;
}

impl ServiceInternal<Ipc> for Ipc {}

/// The event of [`Ipc`]: iceoryx2's counting bit set (which event ids fired) in POSIX shared
/// memory, woken through [`FutexMgmt`].
pub type FutexEvent = event::common::EventImpl<
    RelocatableCountingBitSet,
    FutexMgmt,
    FutexStorage,
    FutexNotifier,
    FutexWaiter,
>;

type FutexStorage = dynamic_storage::posix_shared_memory::Storage<
    event::trigger::State<RelocatableCountingBitSet, FutexMgmt>,
>;

/// The futex word: `IDLE`, `NOTIFIED`, or `SLEEPING` (the listener is blocked in the
/// kernel, so a notifier must wake it; otherwise a notify costs no system call).
#[derive(Debug)]
#[repr(C)]
pub struct FutexMgmt {
    word: AtomicU32,
}

const IDLE: u32 = 0;
const NOTIFIED: u32 = 1;
const SLEEPING: u32 = 2;

// Plain data in shared memory: one u32, no pointers.
unsafe impl ZeroCopySend for FutexMgmt {}

/// The word inside the event's shared memory (mapped for as long as the port that holds
/// this lives: iceoryx2 keeps the storage beside the trigger).
#[derive(Debug)]
struct Word(NonNull<AtomicU32>);

// The word is an atomic in shared memory; every access goes through it.
unsafe impl Send for Word {}
unsafe impl Sync for Word {}

impl Word {
    fn get(&self) -> &AtomicU32 {
        // Valid while the storage is mapped (see the type's comment).
        unsafe { self.0.as_ref() }
    }

    /// Back to `IDLE`, returning what was there. A swap, not a store: it acquires a notify
    /// that landed meanwhile, so the event bits that notifier set are seen by the drain
    /// that follows.
    fn take(&self) -> u32 {
        self.get().swap(IDLE, Ordering::AcqRel)
    }
}

/// `futex(2)` on a word shared between processes (no `FUTEX_PRIVATE_FLAG`).
fn futex(word: &AtomicU32, op: libc::c_int, val: u32, timeout: Option<&libc::timespec>) -> i64 {
    let ts = timeout.map_or(core::ptr::null(), |t| t as *const libc::timespec);
    // SAFETY: the word is a live, aligned u32; the kernel only reads the timespec.
    unsafe { libc::syscall(libc::SYS_futex, word.as_ptr(), op, val, ts, 0usize, 0u32) }
}

fn errno() -> i32 {
    std::io::Error::last_os_error().raw_os_error().unwrap_or(0)
}

#[derive(Debug)]
pub struct FutexNotifier {
    word: Word,
}

impl Abandonable for FutexNotifier {
    unsafe fn abandon_in_place(_this: NonNull<Self>) {}
}

impl event::trigger::HandlerInterface<RelocatableCountingBitSet, FutexMgmt, FutexStorage>
    for FutexNotifier
{
    fn open(
        _name: &event::FileName,
        _config: &event::trigger::Configuration,
        mgmt: &FutexMgmt,
    ) -> Result<Self, event::NotifierOpenError> {
        Ok(Self {
            word: Word(NonNull::from(&mgmt.word)),
        })
    }

    fn notify(&self) -> Result<(), event::NotifierNotifyError> {
        let w = self.word.get();
        if w.swap(NOTIFIED, Ordering::AcqRel) == SLEEPING {
            futex(w, libc::FUTEX_WAKE, 1, None);
        }
        Ok(())
    }
}

#[derive(Debug)]
pub struct FutexWaiter {
    word: Word,
}

impl Abandonable for FutexWaiter {
    unsafe fn abandon_in_place(_this: NonNull<Self>) {}
}

impl FutexWaiter {
    /// Blocks until a notification (or the timeout, or a signal); consumes it.
    fn wait(&self, timeout: Option<Duration>) -> Result<(), event::ListenerWaitError> {
        if self.word.take() == NOTIFIED {
            return Ok(());
        }
        let w = self.word.get();
        let ts = timeout.map(|t| libc::timespec {
            tv_sec: t.as_secs() as libc::time_t,
            tv_nsec: t.subsec_nanos() as libc::c_long,
        });
        // Announce the sleep; a notify in between turned the word to NOTIFIED.
        if w.compare_exchange(IDLE, SLEEPING, Ordering::AcqRel, Ordering::Acquire)
            .is_ok()
            && futex(w, libc::FUTEX_WAIT, SLEEPING, ts.as_ref()) == -1
            && errno() == libc::EINTR
        {
            self.word.take();
            return Err(event::ListenerWaitError::InterruptSignal);
        }
        // Woken, timed out, or the word changed before the kernel looked (EAGAIN).
        self.word.take();
        Ok(())
    }
}

impl event::trigger::WaiterInterface<RelocatableCountingBitSet, FutexMgmt, FutexStorage>
    for FutexWaiter
{
    const IS_FILE_DESCRIPTOR_BASED: bool = false;

    unsafe fn remove(
        _name: &event::FileName,
        _config: &event::trigger::Configuration,
    ) -> Result<bool, named_concept::NamedConceptRemoveError> {
        Ok(true) // nothing outside the event's shared memory
    }

    fn remove_path_hint(
        _value: &event::Path,
    ) -> Result<(), named_concept::NamedConceptPathHintRemoveError> {
        Ok(())
    }

    fn create(
        _name: &event::FileName,
        _config: &event::trigger::Configuration,
        mgmt: &mut MaybeUninit<FutexMgmt>,
    ) -> Result<Self, event::ListenerCreateError> {
        let m = mgmt.write(FutexMgmt {
            word: AtomicU32::new(IDLE),
        });
        Ok(Self {
            word: Word(NonNull::from(&m.word)),
        })
    }

    fn try_wait(&self) -> Result<(), event::ListenerWaitError> {
        self.empty_buffer()
    }

    fn timed_wait(&self, timeout: Duration) -> Result<(), event::ListenerWaitError> {
        self.wait(Some(timeout))
    }

    fn blocking_wait(&self) -> Result<(), event::ListenerWaitError> {
        self.wait(None)
    }

    fn empty_buffer(&self) -> Result<(), event::ListenerWaitError> {
        self.word.take();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{Bus, Role, wait};
    use std::time::Instant;

    fn prefix(name: &str) -> String {
        format!("{name}-{}", std::process::id())
    }

    #[test]
    fn futex_event_wakes_a_blocked_listener_and_times_out_without_one() {
        let bus = Bus::<Ipc>::new(&prefix("futex-wake"), "t").unwrap();
        let l = bus.listener(Role::Actor).unwrap();
        let n = bus.notifier(Role::Actor).unwrap();
        // Nothing sent: the wait times out, and not before its time.
        let t = Instant::now();
        assert!(!wait(&l, Duration::from_millis(30)).unwrap());
        assert!(t.elapsed() >= Duration::from_millis(30));
        // Sent before the wait: taken at once; two notifies are one wake-up.
        n.notify().unwrap();
        n.notify().unwrap();
        assert!(wait(&l, Duration::from_secs(5)).unwrap());
        assert!(!wait(&l, Duration::from_millis(1)).unwrap());
        // Sent while the listener sleeps in the kernel: the word says SLEEPING, the
        // notifier wakes it (a lost wake-up would time out after 20 s).
        let p = bus.prefix().to_string();
        let h = std::thread::spawn(move || {
            let bus2 = Bus::<Ipc>::new(&p, "t2").unwrap();
            let n = bus2.notifier(Role::Actor).unwrap();
            std::thread::sleep(Duration::from_millis(50));
            n.notify().unwrap();
        });
        let t = Instant::now();
        let mut got = false;
        while !got && t.elapsed() < Duration::from_secs(20) {
            got = wait(&l, Duration::from_secs(20)).unwrap();
        }
        assert!(got);
        assert!(t.elapsed() < Duration::from_secs(20));
        h.join().unwrap();
    }

    #[test]
    fn futex_event_carries_many_wake_ups_between_threads() {
        // Ping-pong: every round trip needs both wake-ups delivered, none lost.
        let bus = Bus::<Ipc>::new(&prefix("futex-pingpong"), "a").unwrap();
        let (la, nb) = (
            bus.listener(Role::Actor).unwrap(),
            bus.notifier(Role::Watchdog).unwrap(),
        );
        let p = bus.prefix().to_string();
        let h = std::thread::spawn(move || {
            let bus2 = Bus::<Ipc>::new(&p, "b").unwrap();
            let lb = bus2.listener(Role::Watchdog).unwrap();
            let na = bus2.notifier(Role::Actor).unwrap();
            na.notify().unwrap(); // ready: the listener exists
            for _ in 0..2000 {
                while !wait(&lb, Duration::from_secs(10)).unwrap() {}
                na.notify().unwrap();
            }
        });
        while !wait(&la, Duration::from_secs(10)).unwrap() {}
        for _ in 0..2000 {
            nb.notify().unwrap();
            let t = Instant::now();
            while !wait(&la, Duration::from_secs(10)).unwrap() {
                assert!(t.elapsed() < Duration::from_secs(10), "a wake-up was lost");
            }
        }
        h.join().unwrap();
    }
}
