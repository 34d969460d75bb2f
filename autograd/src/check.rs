//! Finding the op that first produced a NaN or an infinity.
//!
//! A trainer that sees a non-finite loss or gradient norm restores the state
//! before the step and re-runs it inside [`check_finite`]: while the check is
//! on, every op's output is scanned as it is produced (forward), and every
//! gradient a vector-Jacobian product sends to an input is scanned (backward).
//! The first hit of each pass is kept, with the op, its tape node and the
//! same `#12 conv3d(#9,#11) [1,8,8,32,40]` line [`dump`](crate::dump) prints.
//!
//! Off (the default) the only cost is one thread-local flag read per op, the
//! same as the grad-mode flag; scanning costs one pass over each output
//! (about as much as an elementwise op), so it is meant for the re-run only.
//! The flag is per thread, like the tape.

use crate::error::Operand;
use crate::tape::NodeId;
use std::cell::{Cell, RefCell};
use std::fmt;
use tensor::{Element, Tensor};

/// Which pass produced the non-finite values.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Phase {
    /// An op's output value.
    Forward,
    /// A gradient an op's vector-Jacobian product sent to one of its inputs.
    Backward,
}

/// The first op whose output (forward) or input gradient (backward) held a
/// NaN or an infinity.
#[derive(Debug, Clone, PartialEq)]
pub struct NonFinite {
    pub phase: Phase,
    /// The op, as in the tape dump (`conv3d`, `log`, …).
    pub op: &'static str,
    /// The op's node; `None` for an unrecorded op (all inputs constant, or
    /// under `no_grad`), which has no node.
    pub node: Option<NodeId>,
    /// The op's inputs (node ids and shapes).
    pub inputs: Vec<Operand>,
    /// Backward only: the input node whose gradient was non-finite.
    pub grad_of: Option<NodeId>,
    /// Shape of the scanned tensor (the output, or the input gradient).
    pub shape: Vec<usize>,
    /// How many of its elements are NaN, +∞ / −∞.
    pub nan: usize,
    pub inf: usize,
    /// Flat index of the first non-finite element.
    pub first_index: usize,
    /// The node's dump line (`#12 log(#11) [2,3]`); for an unrecorded op the
    /// same format with `const` for the missing id.
    pub line: String,
}

impl fmt::Display for NonFinite {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let what = match (self.phase, self.grad_of) {
            (Phase::Forward, _) => "output".to_string(),
            (Phase::Backward, Some(id)) => format!("gradient for input {id}"),
            (Phase::Backward, None) => "input gradient".to_string(),
        };
        write!(
            f,
            "{} {what} {:?} has {} NaN and {} infinite of {} elements (first at flat index {}): {}",
            self.op,
            self.shape,
            self.nan,
            self.inf,
            self.shape.iter().product::<usize>(),
            self.first_index,
            self.line
        )
    }
}

/// Both passes' first hits of one [`check_finite`] run.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct FiniteReport {
    /// The first op (in execution order) whose output was not finite.
    pub forward: Option<NonFinite>,
    /// The first vector-Jacobian product (in backward order, output to
    /// inputs) that sent a non-finite gradient.
    pub backward: Option<NonFinite>,
}

impl FiniteReport {
    /// `true` if nothing non-finite was seen.
    pub fn is_clean(&self) -> bool {
        self.forward.is_none() && self.backward.is_none()
    }

    /// The earliest cause: the forward hit if there is one (a NaN value makes
    /// NaN gradients downstream), otherwise the backward hit.
    pub fn first(&self) -> Option<&NonFinite> {
        self.forward.as_ref().or(self.backward.as_ref())
    }
}

thread_local! {
    /// `true` inside `check_finite`.
    static CHECKING: Cell<bool> = const { Cell::new(false) };
    /// The first hits so far.
    static REPORT: RefCell<FiniteReport> = RefCell::new(FiniteReport::default());
}

/// Runs `f` with non-finite checking on and returns its result with what was
/// found. Nested calls each report what happened inside them (the outer call
/// does not see the inner call's hits again).
///
/// ```
/// use autograd::{check_finite, Var};
/// use tensor::Tensor;
/// let x = Var::leaf(Tensor::<f64>::from_vec(&[2], vec![1.0, -1.0]).unwrap());
/// let (y, report) = check_finite(|| x.log().unwrap().sum_all().unwrap());
/// let hit = report.forward.expect("log(-1) is NaN");
/// assert_eq!((hit.op, hit.nan), ("log", 1));
/// assert!(y.value().item().unwrap().is_nan());
/// ```
pub fn check_finite<R>(f: impl FnOnce() -> R) -> (R, FiniteReport) {
    let _guard = CheckGuard::new();
    let result = f();
    let report = REPORT.with(|r| std::mem::take(&mut *r.borrow_mut()));
    (result, report)
}

/// `true` inside [`check_finite`] on this thread.
pub fn is_checking_finite() -> bool {
    CHECKING.with(|c| c.get())
}

/// Turns checking on and starts an empty report; restores the outer state
/// (flag and report) when dropped, even on panic.
struct CheckGuard {
    previous: bool,
    outer: FiniteReport,
}

impl CheckGuard {
    fn new() -> Self {
        let previous = CHECKING.with(|c| c.replace(true));
        let outer = REPORT.with(|r| std::mem::take(&mut *r.borrow_mut()));
        CheckGuard { previous, outer }
    }
}

impl Drop for CheckGuard {
    fn drop(&mut self) {
        CHECKING.with(|c| c.set(self.previous));
        let outer = std::mem::take(&mut self.outer);
        REPORT.with(|r| *r.borrow_mut() = outer);
    }
}

/// `(NaN count, infinity count, first flat index)`, or `None` if all finite.
fn scan<T: Element>(t: &Tensor<T>) -> Option<(usize, usize, usize)> {
    let first = t.data().iter().position(|v| !v.is_finite())?;
    let rest = &t.data()[first..];
    let nan = rest.iter().filter(|v| v.is_nan()).count();
    let inf = rest.iter().filter(|v| v.is_infinite()).count();
    Some((nan, inf, first))
}

/// What a hook site says about the op, asked for only on a hit.
#[derive(Clone)]
pub(crate) struct Site {
    pub op: &'static str,
    pub node: Option<NodeId>,
    pub inputs: Vec<Operand>,
    pub grad_of: Option<NodeId>,
    pub line: String,
}

/// Scans `t` if checking is on and `phase` has no hit yet; records the
/// first hit, described by `site()`.
pub(crate) fn observe<T: Element>(phase: Phase, t: &Tensor<T>, site: impl FnOnce() -> Site) {
    if !is_checking_finite() {
        return;
    }
    let taken = REPORT.with(|r| {
        let r = r.borrow();
        match phase {
            Phase::Forward => r.forward.is_some(),
            Phase::Backward => r.backward.is_some(),
        }
    });
    if taken {
        return;
    }
    let Some((nan, inf, first_index)) = scan(t) else {
        return;
    };
    let Site {
        op,
        node,
        inputs,
        grad_of,
        line,
    } = site();
    let hit = NonFinite {
        phase,
        op,
        node,
        inputs,
        grad_of,
        shape: t.shape().to_vec(),
        nan,
        inf,
        first_index,
        line,
    };
    REPORT.with(|r| {
        let mut r = r.borrow_mut();
        match phase {
            Phase::Forward => r.forward = Some(hit),
            Phase::Backward => r.backward = Some(hit),
        }
    });
}
