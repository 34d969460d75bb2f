//! Samples to the network's batches: a loader's [`Sample`]s stacked into
//! the batched [`Inputs`] of `LamvsNet::forward` and the [`Targets`] of the
//! loss. Here, in `data`, so that the network does not depend on the loaders.

use crate::data::Sample;
use crate::error::{MvsError, Result};
use crate::model::{Inputs, Targets};
use tensor::Tensor;

impl Inputs<f32> {
    /// One sample as a batch of one.
    pub fn from_sample(sample: &Sample) -> Result<Self> {
        Self::from_samples(std::slice::from_ref(sample))
    }

    /// Stacks samples of equal view count, size and list length into a batch.
    pub fn from_samples(samples: &[Sample]) -> Result<Self> {
        let Some(first) = samples.first() else {
            return Err(MvsError::invalid("samples", "an empty batch"));
        };
        let stack = |get: &dyn Fn(&Sample) -> &Tensor, field: &'static str| -> Result<Tensor> {
            let shape = get(first).shape().to_vec();
            let mut data = Vec::with_capacity(shape.iter().product::<usize>() * samples.len());
            for s in samples {
                if get(s).shape() != shape.as_slice() {
                    return Err(MvsError::invalid(
                        field,
                        format!(
                            "samples differ in shape: {:?} vs {:?}",
                            get(s).shape(),
                            shape
                        ),
                    ));
                }
                data.extend_from_slice(get(s).data());
            }
            let mut batched = vec![samples.len()];
            batched.extend_from_slice(&shape);
            Ok(Tensor::from_vec(&batched, data)?)
        };
        Ok(Inputs {
            images: stack(&|s| &s.images, "images")?,
            proj: [
                stack(&|s| &s.proj[0], "proj")?,
                stack(&|s| &s.proj[1], "proj")?,
                stack(&|s| &s.proj[2], "proj")?,
            ],
            depth_values: stack(&|s| &s.depth_values, "depth_values")?,
        })
    }
}

impl Targets<f32> {
    /// The ground truth of one sample as a batch of one.
    pub fn from_sample(sample: &Sample) -> Result<Self> {
        Self::from_samples(std::slice::from_ref(sample))
    }

    /// Stacks the ground truth of equally sized samples.
    pub fn from_samples(samples: &[Sample]) -> Result<Self> {
        if samples.is_empty() {
            return Err(MvsError::invalid("samples", "an empty batch"));
        }
        let stack = |s: usize, depth: bool| -> Result<Tensor> {
            let mut data = Vec::new();
            let mut shape: Option<Vec<usize>> = None;
            for sample in samples {
                let gt = sample.gt.as_ref().ok_or_else(|| {
                    MvsError::invalid(
                        "gt",
                        format!(
                            "sample {} of {} has no ground truth",
                            sample.scene,
                            sample.view_ids.first().copied().unwrap_or(0)
                        ),
                    )
                })?;
                let t = if depth { &gt.depth[s] } else { &gt.mask[s] };
                match &shape {
                    None => shape = Some(t.shape().to_vec()),
                    Some(sh) if sh.as_slice() != t.shape() => {
                        return Err(MvsError::invalid(
                            "gt",
                            format!("samples differ in GT shape: {:?} vs {sh:?}", t.shape()),
                        ))
                    }
                    _ => {}
                }
                data.extend_from_slice(t.data());
            }
            let mut batched = vec![samples.len()];
            batched.extend(shape.unwrap_or_default());
            Ok(Tensor::from_vec(&batched, data)?)
        };
        Ok(Targets {
            depth: [stack(0, true)?, stack(1, true)?, stack(2, true)?],
            mask: [stack(0, false)?, stack(1, false)?, stack(2, false)?],
        })
    }
}
