//! The in-memory synthetic corpus: its samples equal what the DTU loader
//! reads from the same scene written by `generate`, and its ground truth is
//! geometrically consistent. Scenes are 64 × 80 with 12 cameras.

use crate::common;
use common::TempDir;

use mvs::data::{DtuTrainConfig, DtuTrainDataset, MvsDataset, Sample};
use mvs::synth::{generate, CorpusConfig, Layouts, SynthCorpus};

const H: usize = 64;
const W: usize = 80;

fn corpus_config(first_seed: u64, scenes: usize) -> CorpusConfig {
    let mut c = CorpusConfig::new(first_seed, scenes, H, W, 5);
    c.synth.views = 12;
    c.synth.score_points = 300;
    c
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

fn assert_same(a: &Sample, b: &Sample) {
    assert_eq!(a.view_ids, b.view_ids);
    assert_eq!(a.light, b.light);
    assert_eq!(a.images.shape(), b.images.shape());
    assert_eq!(a.images.data(), b.images.data(), "8-bit images are exact");
    for s in 0..3 {
        // Text camera files carry ~7 significant digits.
        let (pa, pb) = (a.proj[s].data(), b.proj[s].data());
        for (x, y) in pa.iter().zip(pb) {
            assert!((x - y).abs() <= 1e-5 * x.abs().max(1.0), "proj {x} vs {y}");
        }
    }
    assert!(max_abs_diff(a.depth_values.data(), b.depth_values.data()) < 1e-3);
    let (ga, gb) = (a.gt.as_ref().unwrap(), b.gt.as_ref().unwrap());
    for s in 0..3 {
        assert_eq!(ga.mask[s].data(), gb.mask[s].data(), "stage {s} mask");
        let d = max_abs_diff(ga.depth[s].data(), gb.depth[s].data());
        assert!(d < 1e-3, "stage {s} depth differs by {d}");
    }
}

#[test]
fn corpus_sample_equals_the_dtu_loader_on_the_written_scene() {
    let cc = corpus_config(41, 2);
    let corpus = SynthCorpus::new(cc.clone()).unwrap();
    assert_eq!(corpus.len(), 24);
    // Scene 1 of the corpus is `generate` with seed 42.
    let mut sc = cc.scene_config(1);
    sc.layouts = Layouts {
        dtu: true,
        test: false,
        blended: false,
    };
    let dir = TempDir::new("corpus-vs-dtu");
    generate(&sc, dir.path(), &|| {}).unwrap();
    let mut dc = DtuTrainConfig::new(dir.path().join("dtu"), vec!["scan1".into()]);
    dc.n_views = 5;
    let dtu = DtuTrainDataset::open(dc).unwrap();
    for r in [0usize, 5, 11] {
        let a = corpus.get(12 + r, 9).unwrap();
        assert_eq!(a.view_ids[0], r);
        // DTU order: reference → light.
        let light = a.light.unwrap();
        let b = dtu.get(r * 7 + light, 9).unwrap();
        // The DTU loader shuffles with its own index; compare unshuffled ids as sets.
        let mut ia = a.view_ids[1..].to_vec();
        let mut ib = b.view_ids[1..].to_vec();
        ia.sort();
        ib.sort();
        assert_eq!(ia, ib);
    }
    // Exact equality with shuffling off on both sides.
    let mut cc2 = cc.clone();
    cc2.shuffle_views = false;
    let corpus = SynthCorpus::new(cc2).unwrap();
    let mut dc = DtuTrainConfig::new(dir.path().join("dtu"), vec!["scan1".into()]);
    dc.n_views = 5;
    dc.shuffle_views = false;
    let dtu = DtuTrainDataset::open(dc).unwrap();
    for r in [0usize, 7] {
        let a = corpus.get(12 + r, 0).unwrap();
        let b = dtu.get(r * 7 + a.light.unwrap(), 0).unwrap();
        assert_same(&a, &b);
    }
}

#[test]
fn corpus_is_deterministic_and_shuffles_per_seed() {
    let corpus = SynthCorpus::new(corpus_config(3, 1)).unwrap();
    let a = corpus.get(4, 1).unwrap();
    let b = corpus.get(4, 1).unwrap();
    assert_eq!(a, b);
    let shuffles: std::collections::HashSet<Vec<usize>> = (0..12)
        .map(|s| corpus.get(4, s).unwrap().view_ids)
        .collect();
    assert!(shuffles.len() > 1, "sources should be permuted per seed");
    let other = SynthCorpus::new(corpus_config(4, 1)).unwrap();
    assert_ne!(other.get(4, 1).unwrap().images, a.images);
}

/// Every field of two samples, bit for bit.
fn assert_identical(a: &Sample, b: &Sample) {
    assert_eq!(a.view_ids, b.view_ids);
    assert_eq!(a.light, b.light);
    assert_eq!(a.images.data(), b.images.data());
    assert_eq!(a.depth_values.data(), b.depth_values.data());
    for s in 0..3 {
        assert_eq!(a.proj[s].data(), b.proj[s].data());
        let (ga, gb) = (a.gt.as_ref().unwrap(), b.gt.as_ref().unwrap());
        assert_eq!(ga.mask[s].data(), gb.mask[s].data());
        assert_eq!(ga.depth[s].data(), gb.depth[s].data());
    }
}

#[test]
fn render_cache_returns_identical_samples_and_keeps_its_budget() {
    let plain = SynthCorpus::new(corpus_config(77, 2)).unwrap();
    let mut cc = corpus_config(77, 2);
    cc.cache_bytes = 64 << 20;
    let cached = SynthCorpus::new(cc).unwrap();
    let indices = [0usize, 3, 13, 3, 0, 13];
    for (k, &i) in indices.iter().enumerate() {
        let shuffle_seed = k as u64 % 2;
        assert_identical(
            &plain.get(i, shuffle_seed).unwrap(),
            &cached.get(i, shuffle_seed).unwrap(),
        );
    }
    assert_eq!(plain.cached_bytes(), 0, "no budget, nothing kept");
    // Three distinct samples: at most 15 images of 3·H·W bytes and three
    // depth + mask maps of 8·H·W; at least the three references' maps.
    let held = cached.cached_bytes();
    assert!(
        (3 * 8 * H * W..=3 * (5 * 3 + 8) * H * W).contains(&held),
        "{held} bytes"
    );

    // A budget below one image keeps nothing and still returns the sample.
    let mut tiny = corpus_config(77, 2);
    tiny.cache_bytes = 3 * H * W - 1;
    let tiny = SynthCorpus::new(tiny).unwrap();
    assert_identical(&plain.get(13, 1).unwrap(), &tiny.get(13, 1).unwrap());
    assert_eq!(tiny.cached_bytes(), 0);
}
