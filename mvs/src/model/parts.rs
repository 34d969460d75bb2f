//! Wall time per part of the cascade, for `lamvs bench --parts`: the model
//! times its own steps, so the benchmark needs no copy of the cascade.
//!
//! The parts are those of the reference benchmark's module hooks
//! (`ref/bench_torch.py` `part_times`): FeatureNet (every view), the cost
//! construction of each stage (warp + sample + product + `g_s`, and the
//! view-preserved stacking) and each stage's CostRegNet; the rest of a pass
//! (hypotheses, cameras, softmax, winner-take-all) is its total minus those.
//! Nothing is recorded unless the pass runs inside [`record`]; then each
//! timed step costs two clock reads.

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

impl PartTimes {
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

/// Adds the time until it is dropped to `part` (when inside [`record`]).
#[must_use = "the part's time ends when the guard is dropped"]
pub struct PartGuard {
    part: Part,
    start: Option<Instant>,
}

/// Starts timing `part`: `let _t = parts::time(Part::FeatureNet);`.
pub fn time(part: Part) -> PartGuard {
    let on = ACTIVE.with(|a| a.borrow().is_some());
    PartGuard {
        part,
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
