//! Analyses of trained models beyond the scores of [`crate::eval`].
//!
//! * [`preservation`]: the paper's preservation ratio (SPEC §1.3, §12.8) —
//!   the share of pixels with an informative pairwise cost whose prediction
//!   stays in the GT bin, per stage.

pub mod preservation;

use crate::data::{MvsDataset, Sample};
use crate::error::{MvsError, Result};
use crate::model::{Inputs, LamvsNet, Mode, Targets};
use crate::viz::Picture;

pub use preservation::{classify_stage, PixelClass, StageCounts};

/// One sample's per-stage pixel classes (row-major) and stage sizes.
#[derive(Debug, Clone)]
pub struct SampleClasses {
    pub scene: String,
    pub ref_id: usize,
    /// Per stage, `(h, w)` and the classes.
    pub stages: Vec<((usize, usize), Vec<PixelClass>)>,
}

/// Runs `net` (eval mode) on `sample` and classifies every pixel of each
/// stage with [`classify_stage`] on the model's own per-source costs
/// ([`crate::model::Intermediates::pairwise`]) and the sample's GT.
pub fn preservation_of_sample(
    net: &mut LamvsNet,
    sample: &Sample,
) -> Result<([StageCounts; 3], SampleClasses)> {
    let inputs = Inputs::from_sample(sample)?;
    let targets = Targets::from_sample(sample)?;
    let outputs = net.forward_with_intermediates(&inputs, Mode::Eval)?;
    let inter = outputs
        .intermediates
        .as_ref()
        .ok_or_else(|| MvsError::invalid("model", "the forward kept no intermediates"))?;
    if inter.pairwise.len() != outputs.stages.len() {
        return Err(MvsError::invalid(
            "model",
            format!(
                "{} stages but {} pairwise cost sets",
                outputs.stages.len(),
                inter.pairwise.len()
            ),
        ));
    }
    let mut counts = [StageCounts::default(); 3];
    let mut classes = SampleClasses {
        scene: sample.scene.clone(),
        ref_id: sample.view_ids.first().copied().unwrap_or(0),
        stages: Vec::with_capacity(3),
    };
    for (s, stage) in outputs.stages.iter().enumerate().take(3) {
        let (cls, c) = classify_stage(
            &inter.pairwise[s],
            &stage.hypotheses,
            stage.interval,
            &targets.depth[s],
            &targets.mask[s],
            &stage.depth,
        )?;
        let shape = stage.depth.shape();
        classes.stages.push(((shape[1], shape[2]), cls));
        counts[s] = c;
    }
    Ok((counts, classes))
}

/// Sums [`preservation_of_sample`] over every sample of `dataset`;
/// `keep(scene, ref_id)` chooses the samples whose classes are returned
/// (for pictures). `tick` is called after each sample.
pub fn preservation_of_dataset(
    net: &mut LamvsNet,
    dataset: &dyn MvsDataset,
    keep: &dyn Fn(&str, usize) -> bool,
    tick: &dyn Fn(),
) -> Result<([StageCounts; 3], Vec<SampleClasses>)> {
    let mut total = [StageCounts::default(); 3];
    let mut kept = Vec::new();
    for i in 0..dataset.len() {
        let sample = dataset.get(i, 0)?;
        let (counts, classes) = preservation_of_sample(net, &sample)?;
        for (t, c) in total.iter_mut().zip(&counts) {
            t.add(c);
        }
        if keep(&classes.scene, classes.ref_id) {
            kept.push(classes);
        }
        tick();
    }
    Ok((total, kept))
}

/// The three stages' class maps side by side, each scaled by pixel
/// replication to the finest stage's size (colours of [`PixelClass::colour`]).
pub fn class_picture(classes: &SampleClasses) -> Result<Picture> {
    let Some(&((fh, fw), _)) = classes.stages.last() else {
        return Err(MvsError::invalid("classes", "no stages"));
    };
    let mut pictures = Vec::with_capacity(classes.stages.len());
    for ((h, w), cls) in &classes.stages {
        if *h == 0 || fh % h != 0 || fw % w != 0 || fh / h != fw / w || cls.len() != h * w {
            return Err(MvsError::invalid(
                "classes",
                format!("stage of {h}x{w} does not divide the finest {fh}x{fw}"),
            ));
        }
        let f = fh / h;
        let mut rgb = Vec::with_capacity(fh * fw * 3);
        for y in 0..fh {
            for x in 0..fw {
                rgb.extend_from_slice(&cls[(y / f) * w + x / f].colour());
            }
        }
        pictures.push(Picture {
            height: fh,
            width: fw,
            rgb,
        });
    }
    Picture::side_by_side(&pictures, 4)
}

/// Pictures of equal width one above the other, `gap` white rows between
/// (as [`Picture::side_by_side`]).
pub fn stack_vertically(pictures: &[Picture], gap: usize) -> Result<Picture> {
    let Some(first) = pictures.first() else {
        return Err(MvsError::invalid("pictures", "nothing to stack"));
    };
    let width = first.width;
    let mut rgb = Vec::new();
    let mut height = 0;
    for (i, p) in pictures.iter().enumerate() {
        if p.width != width {
            return Err(MvsError::invalid(
                "pictures",
                format!("widths differ: {} vs {width}", p.width),
            ));
        }
        if i > 0 {
            rgb.resize(rgb.len() + gap * width * 3, 255);
            height += gap;
        }
        rgb.extend_from_slice(&p.rgb);
        height += p.height;
    }
    Ok(Picture { height, width, rgb })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn class_pictures_replicate_coarse_stages() {
        use PixelClass::*;
        let classes = SampleClasses {
            scene: "s".into(),
            ref_id: 0,
            stages: vec![
                ((1, 1), vec![Lost]),
                ((2, 2), vec![Preserved, Invalid, Invalid, Invalid]),
            ],
        };
        let p = class_picture(&classes).unwrap();
        assert_eq!((p.height, p.width), (2, 2 + 4 + 2));
        // Stage 1's single pixel fills its 2 × 2 block.
        for (y, x) in [(0, 0), (0, 1), (1, 0), (1, 1)] {
            let i = (y * p.width + x) * 3;
            assert_eq!(p.rgb[i..i + 3], Lost.colour());
        }
        let i = 6 * 3;
        assert_eq!(p.rgb[i..i + 3], Preserved.colour());
        let both = stack_vertically(&[p.clone(), p], 1).unwrap();
        assert_eq!((both.height, both.width), (5, 8));
        assert!(both.rgb[2 * 8 * 3..3 * 8 * 3].iter().all(|&v| v == 255));
    }
}
