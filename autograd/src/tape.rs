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
use tensor::Element;

/// The index of a node on its tape, printed `#12`. Ids are dense and in
/// creation order, which is a topological order of the graph.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct NodeId(pub usize);

impl fmt::Display for NodeId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "#{}", self.0)
    }
}

/// One recorded step: what ran (with the tensors its backward needs) and the
/// shape it produced.
pub(crate) struct Node<T: Element> {
    pub(crate) op: Op<T>,
    pub(crate) shape: Vec<usize>,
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
        self.nodes.push(Node { op, shape });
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
