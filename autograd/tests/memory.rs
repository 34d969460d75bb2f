//! The memory promises, measured with a counting global allocator:
//! - under `no_grad` a long chain of large ops keeps only the current input
//!   and output alive;
//! - when recording, the tape holds exactly what backward needs (one saved
//!   output per `exp`, nothing for `neg`);
//! - after `backward`, everything but the leaves' gradients is released.
//!
//! The allocator is global: it counts every test of the `it` binary, so each
//! test here runs alone in a child process of the binary
//! (`lamvs_tests::alone`); they also take a lock, and turn the tensor buffer
//! pool off (`tensor::pool::set_enabled(false)`): it keeps released buffers
//! for reuse, which the allocator would count as live; these promises are
//! about what the tape itself holds.

use autograd::{no_grad, Var};
use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use tensor::Tensor;

struct Counting;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static PEAK: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let p = System.alloc(layout);
        if !p.is_null() {
            grew(layout.size());
        }
        p
    }
    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        let p = System.alloc_zeroed(layout);
        if !p.is_null() {
            grew(layout.size());
        }
        p
    }
    unsafe fn dealloc(&self, p: *mut u8, layout: Layout) {
        System.dealloc(p, layout);
        LIVE.fetch_sub(layout.size(), Ordering::SeqCst);
    }
    unsafe fn realloc(&self, p: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        let q = System.realloc(p, layout, new_size);
        if !q.is_null() {
            LIVE.fetch_sub(layout.size(), Ordering::SeqCst);
            grew(new_size);
        }
        q
    }
}

fn grew(size: usize) {
    let now = LIVE.fetch_add(size, Ordering::SeqCst) + size;
    PEAK.fetch_max(now, Ordering::SeqCst);
}

#[global_allocator]
static ALLOCATOR: Counting = Counting;

static SERIAL: Mutex<()> = Mutex::new(());

/// 1M f32: one 4 MiB buffer.
const N: usize = 1 << 20;
const BUFFER: usize = N * std::mem::size_of::<f32>();
/// Bookkeeping allowance (node vectors, shapes, thread-pool state).
const SLACK: usize = 256 * 1024;

fn live() -> usize {
    LIVE.load(Ordering::SeqCst)
}

fn reset_peak() {
    PEAK.store(live(), Ordering::SeqCst);
}

fn peak() -> usize {
    PEAK.load(Ordering::SeqCst)
}

fn mib(bytes: usize) -> f64 {
    bytes as f64 / (1024.0 * 1024.0)
}

/// Starts rayon's pool and the kernels' one-time state outside the measurement.
fn warm_up(x: &Var<f32>) {
    no_grad(|| x.exp().unwrap().add(x).unwrap().sum_all().unwrap());
}

#[test]
fn no_grad_chain_keeps_two_buffers_alive() {
    if !lamvs_tests::alone("memory::no_grad_chain_keeps_two_buffers_alive") {
        return;
    }
    let _serial = SERIAL.lock().unwrap();
    tensor::pool::set_enabled(false);
    let x = Var::leaf(Tensor::from_fn(&[N], |i| 0.25 + (i % 97) as f32 / 97.0));
    warm_up(&x);
    let base = live();
    reset_peak();
    let final_sum = no_grad(|| {
        let mut h = x.clone();
        for step in 0..50 {
            h = match step % 5 {
                0 => h.exp(),
                1 => h.mul_scalar(0.5),
                2 => h.add(&x),
                3 => h.relu(),
                _ => h.sqrt(),
            }
            .unwrap();
            assert!(!h.requires_grad());
        }
        h.sum_all().unwrap().value().item().unwrap()
    });
    let peak_extra = peak() - base;
    println!(
        "no_grad: 50 ops on {} MiB buffers, peak above baseline {:.2} MiB ({:.2} buffers)",
        mib(BUFFER),
        mib(peak_extra),
        peak_extra as f64 / BUFFER as f64
    );
    assert!(final_sum.is_finite());
    assert!(
        peak_extra <= 2 * BUFFER + SLACK,
        "peak {peak_extra} B above baseline"
    );
    assert!(
        live() <= base + SLACK,
        "everything released: {} B left",
        live() - base
    );
}

#[test]
fn into_reshape_moves_an_unshared_buffer() {
    if !lamvs_tests::alone("memory::into_reshape_moves_an_unshared_buffer") {
        return;
    }
    let _serial = SERIAL.lock().unwrap();
    tensor::pool::set_enabled(false);
    let x = Var::constant(Tensor::<f32>::zeros(&[N]));
    let base = live();
    reset_peak();
    let y = x.into_reshape(&[1024, 1024]).unwrap();
    assert!(peak() - base <= SLACK, "no copy: peak {} B", peak() - base);
    assert_eq!(y.shape(), &[1024, 1024]);
    // A shared value is not copied either (tensor buffers are shared
    // copy-on-write), and the original stays intact.
    let alias = y.clone();
    let z = y.into_reshape(&[N]).unwrap();
    assert!(peak() - base <= SLACK, "no copy: peak {} B", peak() - base);
    assert!(z.value().shares_data(alias.value()));
    assert_eq!(alias.shape(), &[1024, 1024]);
    assert_eq!(z.shape(), &[N]);
}

#[test]
fn recording_saves_exactly_what_backward_needs_and_releases_it() {
    if !lamvs_tests::alone("memory::recording_saves_exactly_what_backward_needs_and_releases_it") {
        return;
    }
    let _serial = SERIAL.lock().unwrap();
    tensor::pool::set_enabled(false);
    const PAIRS: usize = 25;
    let x = Var::leaf(Tensor::from_fn(&[N], |i| (i % 89) as f32 / 89.0));
    warm_up(&x);
    let base = live();

    // h ← exp(−h), PAIRS times: neg saves nothing and its output dies as
    // soon as exp has consumed it; exp saves its output.
    let mut h = x.clone();
    for _ in 0..PAIRS {
        h = h.neg().unwrap().exp().unwrap();
    }
    let loss = h.sum_all().unwrap();
    let recorded = live() - base;
    println!(
        "recording: {PAIRS} × (neg, exp) holds {:.2} MiB = {:.3} buffers",
        mib(recorded),
        recorded as f64 / BUFFER as f64
    );
    assert!(recorded >= PAIRS * BUFFER, "{recorded} B");
    assert!(
        recorded <= PAIRS * BUFFER + SLACK,
        "{recorded} B: more than one buffer per exp"
    );

    reset_peak();
    loss.backward().unwrap();
    let peak_extra = peak() - base;
    drop(h);
    drop(loss);
    let after = live() - base;
    println!(
        "backward: peak {:.2} MiB above baseline; afterwards {:.3} buffers remain (the leaf's grad)",
        mib(peak_extra),
        after as f64 / BUFFER as f64
    );
    // Saved outputs are freed as the sweep passes them, so the peak stays
    // below the recorded size plus a few gradient buffers.
    assert!(peak_extra <= (PAIRS + 3) * BUFFER + SLACK, "{peak_extra} B");
    assert!(
        (BUFFER..=BUFFER + SLACK).contains(&after),
        "{after} B left after backward"
    );
    let grad = x.grad().unwrap();
    assert_eq!(grad.shape(), &[N]);
    assert!(grad.all_finite());
}
