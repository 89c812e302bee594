//! The banks' promise of no heap growth after start-up, checked with a counting allocator:
//! once the banks, a `Reconstruction` and a `Pending` table exist, planning and feedback
//! (reconstruct, remember, take, feedback, with and without a bank file, with eviction)
//! allocate nothing.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use nesypr::bank::{
    Banks, DEFAULT_THRESHOLD, Gram, Outcome, Pending, Polarity, Reconstruction, Shape,
};

struct Counting;

thread_local! {
    static ALLOCATIONS: Cell<usize> = const { Cell::new(0) };
}

fn count() {
    let _ = ALLOCATIONS.try_with(|c| c.set(c.get() + 1));
}

// SAFETY: every call is forwarded to the system allocator unchanged; the counter is a
// const-initialized thread-local Cell, which never allocates.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        count();
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        count();
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

/// Allocations made by this thread so far.
fn allocations() -> usize {
    ALLOCATIONS.with(Cell::get)
}

const SHAPE: Shape = Shape {
    units: 256,
    unit_dim: 32,
    chunks: 18,
    slots: 8,
    layers: 2,
    capacity_plus: 64,
    capacity_minus: 48,
};

fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn gram() -> Gram {
    let book: Vec<f32> = (0..SHAPE.units * SHAPE.unit_dim)
        .map(|i| (mix(i as u64) % 2001) as f32 / 1000.0 - 1.0)
        .collect();
    Gram::from_book(&book, SHAPE.units, SHAPE.unit_dim).expect("book")
}

/// Plans 300 tasks with feedback (banks wrap several times) and returns the allocations.
fn allocations_while_planning(banks: &mut Banks) -> usize {
    // The procedures are made before counting; units 0..40 make near-duplicates common.
    let procedures: Vec<Vec<u8>> = (0..300u64)
        .map(|t| {
            (0..SHAPE.procedure_len() as u64)
                .map(|i| (mix(t * 10_000 + i) % 40) as u8)
                .collect()
        })
        .collect();
    let mut out = Reconstruction::new(&SHAPE);
    let mut pending = Pending::new(&SHAPE, 4);
    let before = allocations();
    for (task, r) in procedures.iter().enumerate() {
        let task = task as u64;
        banks.reconstruct(r, &mut out).expect("reconstruct");
        pending.remember(task, &out);
        let outcome = if mix(task).is_multiple_of(3) {
            Outcome::Failure
        } else {
            Outcome::Success
        };
        let plan = pending.take(task).expect("pending");
        banks.feedback(outcome, plan).expect("feedback");
    }
    allocations() - before
}

#[test]
fn planning_and_feedback_allocate_nothing() {
    let before = allocations();
    std::hint::black_box(vec![0u8; 16]);
    assert_eq!(allocations(), before + 1, "the counter sees allocations");

    let mut banks = Banks::in_memory(SHAPE, gram(), DEFAULT_THRESHOLD).expect("banks");
    assert_eq!(allocations_while_planning(&mut banks), 0);
    assert_eq!(
        banks.len(0, Polarity::Plus),
        SHAPE.capacity_plus,
        "M+ wrapped"
    );

    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("banks");
    let mut banks =
        Banks::open(&path, &[9; 32], SHAPE, gram(), DEFAULT_THRESHOLD).expect("bank file");
    assert_eq!(allocations_while_planning(&mut banks), 0);
    assert_eq!(
        banks.len(1, Polarity::Minus),
        SHAPE.capacity_minus,
        "M- wrapped"
    );
}
