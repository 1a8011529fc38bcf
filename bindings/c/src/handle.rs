//! What every handle shares: a magic number per kind (a pointer that is not a live handle of
//! that kind is refused, best effort), the thread it belongs to, the open/close life cycle,
//! and fixed slots for loans and views whose tokens name slot and generation.

use std::cell::Cell;
use std::sync::atomic::{AtomicU32, AtomicU64, Ordering};

use crate::status::{gmmdet_status, Error, GMMDET_OK};

/// Written over a handle's magic when it is closed, so a dangling copy is refused while the
/// memory is not yet reused.
const CLOSED: u64 = 0xdead_dead_dead_dead;

/// A kind of handle: the magic number it starts with and its name in messages.
pub(crate) trait Handle {
    const MAGIC: u64;
    const KIND: &'static str;
    fn magic(&self) -> &AtomicU64;
}

/// The handle `p` points to, if it is a live one of kind `T`.
///
/// # Safety
/// `p` is NULL or points to memory the caller may read; a pointer to a live `T` (from
/// [`into_raw`]) is accepted, anything else is refused as far as its first word tells.
pub(crate) unsafe fn live<'a, T: Handle>(p: *const T, arg: &'static str) -> Result<&'a T, Error> {
    if p.is_null() {
        return Err(Error::Null(arg));
    }
    if !p.is_aligned() {
        return Err(Error::Handle(format!(
            "{arg} ({p:p}) is not a {} handle: misaligned",
            T::KIND
        )));
    }
    // SAFETY: non-NULL and aligned (a T's alignment is at least an AtomicU64's, which every
    // handle holds); the caller promises its first word is readable. Every handle is repr(C)
    // with its magic at offset 0, so only that word is read, as an atomic, before `p` is
    // trusted to point at a whole T (it may point at a smaller handle of another kind).
    let magic = unsafe { &*p.cast::<AtomicU64>() }.load(Ordering::Acquire);
    if magic != T::MAGIC {
        return Err(Error::Handle(format!(
            "{arg} ({p:p}) is not a live {} handle (closed, or another kind)",
            T::KIND
        )));
    }
    // SAFETY: its magic says `p` is a live T made by `into_raw`.
    Ok(unsafe { &*p })
}

/// Boxes a new handle for the caller.
pub(crate) fn into_raw<T>(handle: T) -> *mut T {
    Box::into_raw(Box::new(handle))
}

/// Frees `*pp` and sets it to NULL once `may_close` allows; NULL is already closed.
///
/// # Safety
/// `pp` is NULL or points to a writable pointer that is NULL or was returned by [`into_raw`]
/// for a `T` and not freed since (a freed one is refused only as far as [`live`] can tell).
pub(crate) unsafe fn close<T: Handle>(
    pp: *mut *mut T,
    arg: &'static str,
    may_close: impl FnOnce(&T) -> Result<(), Error>,
) -> Result<gmmdet_status, Error> {
    if pp.is_null() {
        return Err(Error::Null(arg));
    }
    if !pp.is_aligned() {
        return Err(Error::Argument(format!("{arg} ({pp:p}) is misaligned")));
    }
    // SAFETY: non-NULL, aligned, and the caller's to read.
    let p = unsafe { *pp };
    if p.is_null() {
        return Ok(GMMDET_OK);
    }
    // SAFETY: as this function's contract.
    let h = unsafe { live(p, arg) }?;
    may_close(h)?;
    h.magic().store(CLOSED, Ordering::Release);
    // SAFETY: `p` came from `into_raw` (its magic says so) and is freed once: the caller's
    // pointer is cleared below, and the magic no longer matches for a copy of it.
    drop(unsafe { Box::from_raw(p) });
    // SAFETY: `pp` was read above; writable by the contract.
    unsafe { *pp = std::ptr::null_mut() };
    Ok(GMMDET_OK)
}

/// The thread a publisher or subscriber was opened on: iceoryx2 ports may not move.
///
/// Threads are told apart by an id of our own rather than `std::thread::ThreadId`: reading
/// that needs `thread::current()`, which allocates a handle on a thread Rust did not start (every
/// thread of a C host) and never frees the main thread's, a leak memory checkers report.
#[derive(Debug)]
pub(crate) struct Owner(u64);

thread_local! {
    /// This thread's id, 0 until first asked for. Const-initialised without a destructor:
    /// reading it never allocates.
    static THREAD_ID: Cell<u64> = const { Cell::new(0) };
}

/// A number no other thread of the process has (ids are never reused).
fn thread_id() -> u64 {
    static NEXT: AtomicU64 = AtomicU64::new(1);
    THREAD_ID.with(|id| {
        if id.get() == 0 {
            id.set(NEXT.fetch_add(1, Ordering::Relaxed));
        }
        id.get()
    })
}

impl Owner {
    pub(crate) fn here() -> Self {
        Owner(thread_id())
    }

    pub(crate) fn check(&self, kind: &str) -> Result<(), Error> {
        let me = thread_id();
        if me == self.0 {
            Ok(())
        } else {
            Err(Error::Thread(format!(
                "this {kind} belongs to the thread that opened it (gmmdet thread {}), not to this one (gmmdet thread {me}); open one per thread",
                self.0
            )))
        }
    }
}

/// Distinguishes one handle's tokens from another's (never 0, so no token is 0).
fn next_tag() -> u32 {
    static TAGS: AtomicU32 = AtomicU32::new(1);
    loop {
        let t = TAGS.fetch_add(1, Ordering::Relaxed);
        if t != 0 {
            return t;
        }
    }
}

/// Bits of a token holding the slot; the generation sits above them, the handle's tag in the
/// high 32 bits.
const SLOT_BITS: u32 = 4;
const GENERATION_MASK: u32 = u32::MAX >> SLOT_BITS;

/// At most `N` items (loans or views) held in place, each named by a token made of this
/// handle's tag, a generation counted per slot and the slot: a token that was used up, copied,
/// or made by another handle names no item. Nothing here allocates.
pub(crate) struct Slots<T, const N: usize> {
    items: [Option<T>; N],
    generations: [u32; N],
    tag: u32,
}

impl<T, const N: usize> Slots<T, N> {
    pub(crate) fn new() -> Self {
        const { assert!(N <= 1 << SLOT_BITS) };
        Self {
            items: std::array::from_fn(|_| None),
            generations: [0; N],
            tag: next_tag(),
        }
    }

    pub(crate) fn is_full(&self) -> bool {
        self.items.iter().all(Option::is_some)
    }

    /// Stores `item` in a free slot (the caller checked [`Slots::is_full`]); returns its token
    /// and the item in place.
    pub(crate) fn insert(&mut self, item: T) -> (u64, &mut T) {
        let slot = self
            .items
            .iter()
            .position(Option::is_none)
            .expect("the caller checked for a free slot");
        let generation = self.generations[slot].wrapping_add(1) & GENERATION_MASK;
        self.generations[slot] = generation;
        let token =
            (u64::from(self.tag) << 32) | (u64::from(generation) << SLOT_BITS) | slot as u64;
        (token, self.items[slot].insert(item))
    }

    /// Takes the item `token` names, if it is held.
    pub(crate) fn take(&mut self, token: u64) -> Option<T> {
        let slot = self.slot_of(token)?;
        self.items[slot].take()
    }

    /// Drops every item (before the port they came from).
    pub(crate) fn clear(&mut self) {
        self.items.iter_mut().for_each(|i| *i = None);
    }

    fn slot_of(&self, token: u64) -> Option<usize> {
        let slot = (token & ((1 << SLOT_BITS) - 1)) as usize;
        let generation = (token >> SLOT_BITS) as u32 & GENERATION_MASK;
        let ok = (token >> 32) as u32 == self.tag
            && slot < N
            && self.generations[slot] == generation
            && self.items[slot].is_some();
        ok.then_some(slot)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_name_one_item_once() {
        let mut a: Slots<u32, 2> = Slots::new();
        let mut b: Slots<u32, 2> = Slots::new();
        let (t1, _) = a.insert(1);
        let (t2, _) = a.insert(2);
        assert!(a.is_full() && t1 != t2 && t1 != 0 && t2 != 0);
        let (tb, _) = b.insert(9);
        assert_eq!(a.take(tb), None, "another handle's token");
        assert_eq!(b.take(t1), None);
        assert_eq!(a.take(t1), Some(1));
        assert_eq!(a.take(t1), None, "used twice");
        let (t3, _) = a.insert(3);
        assert_ne!(t3, t1, "the slot's generation moved on");
        assert_eq!(a.take(t1), None, "stale");
        assert_eq!(a.take(0), None);
        assert_eq!(a.take(u64::MAX), None);
        assert_eq!((a.take(t2), a.take(t3)), (Some(2), Some(3)));
        assert!(!a.is_full());
    }
}
