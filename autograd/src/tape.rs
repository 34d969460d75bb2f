//! The tape: an arena of [`Node`]s in creation order, one live tape per
//! thread and element type, and the no-grad switch.
//!
//! # Ownership and threads
//!
//! Every recorded [`Var`](crate::Var) holds an `Rc` of the tape it was
//! recorded on, and the thread keeps only a weak pointer to its "current"
//! tape. So the tape lives exactly as long as some result of it is alive:
//! forgetting to call `backward` leaks nothing, and `backward` empties it.
//! New ops go to the current tape; once it is consumed or dropped the next
//! recorded op starts a fresh one. `Rc` makes `Var` `!Send`, so a graph can
//! never cross threads: each thread (each test, each worker) records its own
//! tapes, with no locks. Kernels inside an op still run in parallel (rayon).

use crate::op::Op;
use std::any::{Any, TypeId};
use std::cell::{Cell, RefCell};
use std::fmt;
use std::rc::{Rc, Weak};
use tensor::{Element, Tensor};

/// The index of a node on its tape, printed `#12`. Ids are dense and in
/// creation order, which is a topological order of the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct NodeId(pub usize);

impl fmt::Display for NodeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "#{}", self.0)
    }
}

/// One recorded step: what ran (with the tensors its backward needs), the
/// shape it produced and the [`tag`] that was current when it was recorded.
pub(crate) struct Node<T: Element> {
    pub(crate) op: Op<T>,
    pub(crate) shape: Vec<usize>,
    pub(crate) tag: u16,
}

/// The arena. `serial` tells tapes apart (a leaf caches its node id per tape
/// serial); `consumed` is set by `backward`, after which the tape only exists
/// so that stale `Var`s can report a clear error.
pub(crate) struct Tape<T: Element> {
    pub(crate) serial: u64,
    pub(crate) nodes: Vec<Node<T>>,
    pub(crate) consumed: bool,
}

pub(crate) type TapeRef<T> = Rc<RefCell<Tape<T>>>;

impl<T: Element> Tape<T> {
    pub(crate) fn push(&mut self, op: Op<T>, shape: Vec<usize>) -> NodeId {
        let id = NodeId(self.nodes.len());
        let tag = current_tag();
        self.nodes.push(Node { op, shape, tag });
        id
    }

    /// The dump line of node `id`.
    pub(crate) fn line(&self, id: NodeId) -> String {
        format_node(id, &self.nodes[id.0])
    }

    /// One line per node: `#12 conv3d(#9,#11) [1,8,8,32,40]`.
    pub(crate) fn dump(&self) -> String {
        let mut out = String::new();
        if self.consumed {
            out.push_str("(tape consumed by backward)\n");
        }
        for (i, node) in self.nodes.iter().enumerate() {
            out.push_str(&format_node(NodeId(i), node));
            out.push('\n');
        }
        out
    }
}

pub(crate) fn format_node<T: Element>(id: NodeId, node: &Node<T>) -> String {
    let inputs: Vec<String> = node
        .op
        .inputs()
        .iter()
        .map(|input| input.map_or_else(|| "const".to_string(), |id| id.to_string()))
        .collect();
    let shape: Vec<String> = node.shape.iter().map(|n| n.to_string()).collect();
    let mut line = format!("{id} {}", node.op.name());
    if !node.op.is_leaf() {
        line.push_str(&format!("({})", inputs.join(",")));
    }
    line.push_str(&format!(" [{}]", shape.join(",")));
    let attributes = node.op.attributes();
    if !attributes.is_empty() {
        line.push_str(&format!(" {attributes}"));
    }
    line
}

thread_local! {
    /// `false` inside `no_grad`.
    static RECORDING: Cell<bool> = const { Cell::new(true) };
    /// Per element type, a weak pointer to this thread's current tape.
    static CURRENT: RefCell<Vec<(TypeId, Weak<dyn Any>)>> = const { RefCell::new(Vec::new()) };
    /// Source of tape serials.
    static NEXT_SERIAL: Cell<u64> = const { Cell::new(0) };
}

/// This thread's live, unconsumed tape for `T`, if there is one.
pub(crate) fn live_tape<T: Element>() -> Option<TapeRef<T>> {
    CURRENT.with(|current| {
        current
            .borrow()
            .iter()
            .find(|(t, _)| *t == TypeId::of::<T>())
            .and_then(|(_, weak)| weak.upgrade())
            .and_then(|any| any.downcast::<RefCell<Tape<T>>>().ok())
            .filter(|tape| !tape.borrow().consumed)
    })
}

/// This thread's live tape for `T`, started if there is none.
pub(crate) fn current_tape<T: Element>() -> TapeRef<T> {
    if let Some(tape) = live_tape::<T>() {
        return tape;
    }
    let serial = NEXT_SERIAL.with(|next| next.replace(next.get() + 1));
    let tape: TapeRef<T> = Rc::new(RefCell::new(Tape {
        serial,
        nodes: Vec::new(),
        consumed: false,
    }));
    let as_any: Rc<dyn Any> = tape.clone();
    let weak = Rc::downgrade(&as_any);
    CURRENT.with(|current| {
        let mut current = current.borrow_mut();
        match current.iter_mut().find(|(t, _)| *t == TypeId::of::<T>()) {
            Some(slot) => slot.1 = weak,
            None => current.push((TypeId::of::<T>(), weak)),
        }
    });
    tape
}

/// The dump of this thread's live tape for `T` (empty if there is none, e.g.
/// after `backward` consumed it). Same format as
/// [`Var::dump_graph`](crate::Var::dump_graph).
pub fn dump<T: Element>() -> String {
    live_tape::<T>().map_or_else(String::new, |tape| tape.borrow().dump())
}

/// `true` unless inside [`no_grad`].
pub fn is_recording() -> bool {
    RECORDING.with(|r| r.get())
}

/// Runs `f` without recording: every op inside returns a constant `Var` (no
/// node, no saved tensors), so intermediates are freed as soon as they are
/// dropped. PyTorch: `with torch.no_grad(): ...`. Nests; restores the previous
/// mode even if `f` panics.
pub fn no_grad<R>(f: impl FnOnce() -> R) -> R {
    let _guard = NoGradGuard::new();
    f()
}

/// Scoped form of [`no_grad`]: recording is off until the guard is dropped.
pub struct NoGradGuard {
    previous: bool,
}

impl NoGradGuard {
    pub fn new() -> Self {
        let previous = RECORDING.with(|r| r.replace(false));
        NoGradGuard { previous }
    }
}

impl Default for NoGradGuard {
    fn default() -> Self {
        Self::new()
    }
}

impl Drop for NoGradGuard {
    fn drop(&mut self) {
        RECORDING.with(|r| r.set(self.previous));
    }
}

// ---------------------------------------------------------------------------
// Audit: step scopes and the op recorder
// ---------------------------------------------------------------------------

/// One entry of the scope stack: a paper step (`stage 2`, `source 3`) or a
/// module under its official name (`feature.conv0.1`). `serial` tells two
/// calls of the same module apart (a recorder sees where one call ends).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Scope {
    pub serial: u64,
    pub label: String,
    /// `true` for a module scope (its last op is the module's output).
    pub module: bool,
}

/// An op's output value as a recorder sees it (the element types are f32 and f64).
#[derive(Debug, Clone, Copy)]
pub enum Values<'a> {
    F32(&'a Tensor<f32>),
    F64(&'a Tensor<f64>),
    /// Another element type: the recorder sees only the shape.
    Other(&'a [usize]),
}

impl<'a> Values<'a> {
    /// The view of a tensor of any element type.
    pub fn of<T: Element>(t: &'a Tensor<T>) -> Self {
        let any: &dyn Any = t;
        if let Some(t) = any.downcast_ref::<Tensor<f32>>() {
            Values::F32(t)
        } else if let Some(t) = any.downcast_ref::<Tensor<f64>>() {
            Values::F64(t)
        } else {
            Values::Other(t.shape())
        }
    }
}

/// What a [`Recorder`] is told about one op.
pub struct OpEvent<'a> {
    pub phase: crate::check::Phase,
    /// The op (`conv2d`, …), or a probe's label.
    pub op: &'static str,
    /// The op's tape node (recorded ops, and every backward event).
    pub node: Option<NodeId>,
    /// Forward: the addresses of the input values (a recorder maps them to
    /// the records that produced them); empty for probes and backward.
    pub input_addrs: &'a [usize],
    pub input_shapes: &'a [Vec<usize>],
    /// Forward: the output; backward: the gradient of the node's output.
    pub value: Values<'a>,
    /// Forward: the address of the output value.
    pub addr: usize,
    /// The scope stack, outermost first (empty in backward).
    pub scopes: &'a [Scope],
}

/// Receives every op of this thread while installed by [`record_ops`].
pub trait Recorder {
    fn record(&mut self, event: &OpEvent<'_>);
}

thread_local! {
    /// `true` while a recorder is installed: the only thing an op reads when
    /// auditing is off.
    static AUDITING: Cell<bool> = const { Cell::new(false) };
    static RECORDER: RefCell<Option<Rc<RefCell<dyn Recorder>>>> = const { RefCell::new(None) };
    static SCOPES: RefCell<Vec<Scope>> = const { RefCell::new(Vec::new()) };
    static NEXT_SCOPE: Cell<u64> = const { Cell::new(0) };
}

/// `true` while [`record_ops`] runs on this thread.
#[inline]
pub fn is_auditing() -> bool {
    AUDITING.with(|a| a.get())
}

/// Runs `f` with `recorder` receiving every op of this thread (forward
/// results, probes, backward gradients), then removes it (also on panic).
/// Nested calls replace the outer recorder for their duration.
pub fn record_ops<R>(recorder: Rc<RefCell<dyn Recorder>>, f: impl FnOnce() -> R) -> R {
    struct Restore(Option<Rc<RefCell<dyn Recorder>>>, bool);
    impl Drop for Restore {
        fn drop(&mut self) {
            RECORDER.with(|r| *r.borrow_mut() = self.0.take());
            AUDITING.with(|a| a.set(self.1));
        }
    }
    let previous = RECORDER.with(|r| r.borrow_mut().replace(recorder));
    let _restore = Restore(previous, AUDITING.with(|a| a.replace(true)));
    f()
}

/// Pops the scope it pushed when dropped (a no-op when auditing was off).
#[must_use = "the scope ends when the guard is dropped"]
pub struct ScopeGuard {
    depth: Option<usize>,
}

impl Drop for ScopeGuard {
    fn drop(&mut self) {
        if let Some(depth) = self.depth {
            SCOPES.with(|s| s.borrow_mut().truncate(depth));
        }
    }
}

fn push_scope(label: String, module: bool) -> ScopeGuard {
    let serial = NEXT_SCOPE.with(|n| n.replace(n.get() + 1));
    let depth = SCOPES.with(|s| {
        let mut s = s.borrow_mut();
        s.push(Scope {
            serial,
            label,
            module,
        });
        s.len() - 1
    });
    ScopeGuard { depth: Some(depth) }
}

/// A paper-step scope (`let _s = autograd::scope("softmax");`): every op
/// until the guard drops carries the label. Without a recorder: one flag read.
#[inline]
pub fn scope(label: &'static str) -> ScopeGuard {
    scope_with(|| label.to_string())
}

/// [`scope`] with a label built only while auditing (`|| format!("source {k}")`).
#[inline]
pub fn scope_with(label: impl FnOnce() -> String) -> ScopeGuard {
    if !is_auditing() {
        return ScopeGuard { depth: None };
    }
    push_scope(label(), false)
}

/// A module scope under the module's official name (`feature.conv0.1`).
#[inline]
pub fn module_scope(name: &str) -> ScopeGuard {
    if !is_auditing() {
        return ScopeGuard { depth: None };
    }
    push_scope(name.to_string(), true)
}

/// Reports a value computed outside the op wrappers (plain tensor code such
/// as winner-take-all) to the recorder, as an op named `label`.
#[inline]
pub fn probe<T: Element>(label: &'static str, value: &Tensor<T>) {
    if is_auditing() {
        emit(
            crate::check::Phase::Forward,
            label,
            None,
            &[],
            &[],
            value,
            0,
        );
    }
}

/// The hook in every op wrapper's result path.
#[inline]
pub(crate) fn audit_forward<T: Element>(
    op: &'static str,
    node: Option<NodeId>,
    input_addrs: &[usize],
    input_shapes: &[Vec<usize>],
    value: &Rc<Tensor<T>>,
) {
    if is_auditing() {
        let addr = Rc::as_ptr(value) as usize;
        emit(
            crate::check::Phase::Forward,
            op,
            node,
            input_addrs,
            input_shapes,
            value,
            addr,
        );
    }
}

/// The hook in `backward`: the gradient reaching node `node`'s output.
#[inline]
pub(crate) fn audit_backward<T: Element>(op: &'static str, node: NodeId, d_out: &Tensor<T>) {
    if is_auditing() {
        emit(
            crate::check::Phase::Backward,
            op,
            Some(node),
            &[],
            &[],
            d_out,
            0,
        );
    }
}

fn emit<T: Element>(
    phase: crate::check::Phase,
    op: &'static str,
    node: Option<NodeId>,
    input_addrs: &[usize],
    input_shapes: &[Vec<usize>],
    value: &Tensor<T>,
    addr: usize,
) {
    let Some(recorder) = RECORDER.with(|r| r.borrow().clone()) else {
        return;
    };
    let scopes = SCOPES.with(|s| s.borrow().clone());
    let event = OpEvent {
        phase,
        op,
        node,
        input_addrs,
        input_shapes,
        value: Values::of(value),
        addr,
        scopes: if phase == crate::check::Phase::Forward {
            &scopes
        } else {
            &[]
        },
    };
    // A recorder that records ops itself would re-enter: such ops are skipped.
    if let Ok(mut r) = recorder.try_borrow_mut() {
        r.record(&event);
    };
}

// ---------------------------------------------------------------------------
// Tags: backward time per part of a model
// ---------------------------------------------------------------------------

thread_local! {
    /// The tag new nodes get (0 = untagged).
    static TAG: Cell<u16> = const { Cell::new(0) };
    /// Backward seconds and node counts per tag while [`time_backward`] runs.
    static TAG_TIMES: RefCell<Option<TagTimes>> = const { RefCell::new(None) };
}

/// Per tag (the index), the time `backward` spent in the VJPs of the nodes
/// recorded under that tag, and how many such nodes ran; index 0 holds the
/// untagged nodes. Each node's share is its whole step: the VJP, adding its
/// input gradients into the accumulators, and freeing its saved tensors.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TagTimes {
    pub seconds: Vec<f64>,
    pub nodes: Vec<usize>,
}

impl TagTimes {
    fn add(&mut self, tag: u16, seconds: f64) {
        let i = usize::from(tag);
        if self.seconds.len() <= i {
            self.seconds.resize(i + 1, 0.0);
            self.nodes.resize(i + 1, 0);
        }
        self.seconds[i] += seconds;
        self.nodes[i] += 1;
    }

    /// Seconds of tag `tag` (0 if no node of it ran).
    pub fn seconds_of(&self, tag: u16) -> f64 {
        self.seconds.get(usize::from(tag)).copied().unwrap_or(0.0)
    }

    /// Nodes of tag `tag` whose VJP ran.
    pub fn nodes_of(&self, tag: u16) -> usize {
        self.nodes.get(usize::from(tag)).copied().unwrap_or(0)
    }
}

/// The tag nodes recorded now get (0 unless inside a [`tag`] guard).
#[inline]
pub fn current_tag() -> u16 {
    TAG.with(|t| t.get())
}

/// Restores the previous tag when dropped.
#[must_use = "the tag ends when the guard is dropped"]
pub struct TagGuard {
    previous: u16,
}

impl Drop for TagGuard {
    fn drop(&mut self) {
        TAG.with(|t| t.set(self.previous));
    }
}

/// Every node recorded on this thread until the guard drops carries `tag`
/// (`let _t = autograd::tag(3);`), so [`time_backward`] can attribute its
/// backward time to the part of the model that created it. Nests; tags mean
/// nothing to autograd itself and never change a value.
pub fn tag(tag: u16) -> TagGuard {
    TagGuard {
        previous: TAG.with(|t| t.replace(tag)),
    }
}

/// `true` while [`time_backward`] runs on this thread.
#[inline]
pub(crate) fn is_timing_backward() -> bool {
    TAG_TIMES.with(|t| t.borrow().is_some())
}

/// Adds one node's backward step to the running [`time_backward`].
pub(crate) fn add_backward_time(tag: u16, seconds: f64) {
    TAG_TIMES.with(|t| {
        if let Some(times) = t.borrow_mut().as_mut() {
            times.add(tag, seconds);
        }
    });
}

/// Runs `f` (typically `loss.backward()`) and returns its result with the
/// backward time per node tag. Off (the default), `backward` reads one flag
/// per call and no clock. Nested calls record into the innermost.
pub fn time_backward<R>(f: impl FnOnce() -> R) -> (R, TagTimes) {
    struct Restore(Option<Option<TagTimes>>);
    impl Drop for Restore {
        fn drop(&mut self) {
            if let Some(outer) = self.0.take() {
                TAG_TIMES.with(|t| *t.borrow_mut() = outer);
            }
        }
    }
    let outer = TAG_TIMES.with(|t| t.borrow_mut().replace(TagTimes::default()));
    let mut restore = Restore(Some(outer));
    let result = f();
    let times = TAG_TIMES.with(|t| t.borrow_mut().take());
    if let Some(outer) = restore.0.take() {
        TAG_TIMES.with(|t| *t.borrow_mut() = outer);
    }
    (result, times.unwrap_or_default())
}
