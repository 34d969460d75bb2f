//! Wall time per part of the cascade, for `lamvs bench --parts`: the model
//! times its own steps, so the benchmark needs no copy of the cascade.
//!
//! The parts are those of the reference benchmark's module hooks
//! (`reference/bench_torch.py` `part_times`): FeatureNet (every view), the cost
//! construction of each stage (warp + sample + product + `g_s`, and the
//! view-preserved stacking) and each stage's CostRegNet; the rest of a pass
//! (hypotheses, cameras, softmax, winner-take-all) is its total minus those.
//! Nothing is recorded unless the pass runs inside [`record`]; then each
//! timed step costs two clock reads.
//!
//! Backward: inside [`record`], every autograd node a part records carries
//! the part's [`autograd::tag`]; [`record_backward`] runs `backward` under
//! [`autograd::time_backward`] and sums the VJP time of each part's nodes, so
//! a train step splits per part too, with no second copy of the backward.

use std::cell::RefCell;
use std::time::Instant;

/// One timed part of the cascade; stages are 0-based (coarse → fine).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Part {
    FeatureNet,
    CostConstruction(usize),
    CostRegNet(usize),
}

/// Seconds spent in each [`Part`] during [`record`].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PartTimes {
    pub featurenet: f64,
    pub cost_construction: [f64; 3],
    pub costregnet: [f64; 3],
}

impl Part {
    /// The part's autograd tag: 1 FeatureNet, 2–4 cost construction of stage
    /// 1–3, 5–7 CostRegNet of stage 1–3 (0 stays "untagged": the rest).
    pub fn tag(self) -> u16 {
        match self {
            Part::FeatureNet => 1,
            Part::CostConstruction(s) => 2 + s.min(2) as u16,
            Part::CostRegNet(s) => 5 + s.min(2) as u16,
        }
    }

    /// Every part, in the order of the table.
    pub fn all() -> [Part; 7] {
        [
            Part::FeatureNet,
            Part::CostConstruction(0),
            Part::CostConstruction(1),
            Part::CostConstruction(2),
            Part::CostRegNet(0),
            Part::CostRegNet(1),
            Part::CostRegNet(2),
        ]
    }
}

impl PartTimes {
    /// The seconds of `part`.
    pub fn get(&self, part: Part) -> f64 {
        match part {
            Part::FeatureNet => self.featurenet,
            Part::CostConstruction(s) => self.cost_construction[s.min(2)],
            Part::CostRegNet(s) => self.costregnet[s.min(2)],
        }
    }

    fn add(&mut self, part: Part, seconds: f64) {
        match part {
            Part::FeatureNet => self.featurenet += seconds,
            Part::CostConstruction(s) => self.cost_construction[s.min(2)] += seconds,
            Part::CostRegNet(s) => self.costregnet[s.min(2)] += seconds,
        }
    }

    /// The sum over all parts.
    pub fn sum(&self) -> f64 {
        self.featurenet
            + self.cost_construction.iter().sum::<f64>()
            + self.costregnet.iter().sum::<f64>()
    }
}

thread_local! {
    static ACTIVE: RefCell<Option<PartTimes>> = const { RefCell::new(None) };
}

/// Runs `f` (typically a forward pass on this thread) and returns its result
/// with the time spent in each part. Nested calls record into the innermost.
pub fn record<R>(f: impl FnOnce() -> R) -> (R, PartTimes) {
    let outer = ACTIVE.with(|a| a.borrow_mut().replace(PartTimes::default()));
    let result = f();
    let times = ACTIVE.with(|a| std::mem::replace(&mut *a.borrow_mut(), outer));
    (result, times.unwrap_or_default())
}

/// Backward time per part of the graphs recorded inside [`record`]: runs
/// `f` (typically `loss.backward()`) and returns its result, the seconds of
/// each part's nodes and those of the untagged rest (loss, softmax, …).
pub fn record_backward<R>(f: impl FnOnce() -> R) -> (R, PartTimes, f64) {
    let (result, tags) = autograd::time_backward(f);
    let mut times = PartTimes::default();
    for part in Part::all() {
        times.add(part, tags.seconds_of(part.tag()));
    }
    (result, times, tags.seconds_of(0))
}

/// Adds the time until it is dropped to `part` (when inside [`record`]) and
/// tags the autograd nodes recorded meanwhile with the part.
#[must_use = "the part's time ends when the guard is dropped"]
pub struct PartGuard {
    part: Part,
    start: Option<Instant>,
    _tag: Option<autograd::TagGuard>,
}

/// Starts timing `part`: `let _t = parts::time(Part::FeatureNet);`.
pub fn time(part: Part) -> PartGuard {
    let on = ACTIVE.with(|a| a.borrow().is_some());
    PartGuard {
        part,
        _tag: on.then(|| autograd::tag(part.tag())),
        start: on.then(Instant::now),
    }
}

impl Drop for PartGuard {
    fn drop(&mut self) {
        if let Some(start) = self.start {
            let seconds = start.elapsed().as_secs_f64();
            ACTIVE.with(|a| {
                if let Some(times) = a.borrow_mut().as_mut() {
                    times.add(self.part, seconds);
                }
            });
        }
    }
}
