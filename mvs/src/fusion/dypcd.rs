//! The two dynamic consistency filters of SPEC §9.2 (dypcd_dtu) and §9.3
//! (dypcd) on one reference view.
//!
//! Per pixel and source, [`PairGeometry::reproject`] gives `dist`, `d_re` and
//! `û`; `Δd = |d_re − D_r|` (f32), `ρ = Δd / D_r` (f32). Level `ℓ = 2 … 10`
//! (`κ = ℓ − 2`) accepts the source when
//!
//! ```text
//! dypcd_dtu: dist < 0.65 + 0.05κ  ∧  Δd < a·(κ + 1)  ∧  û > 0.15     (a = 0.25 mm · scale)
//! dypcd:     dist < ℓ · 1/4        ∧  ρ  < ℓ · 1/1300
//! ```
//!
//! Both thresholds grow with `ℓ`, so a source accepted at level `κ₀` is
//! accepted at every looser level: each source is tested once for its first
//! accepting level and added to the counts `n_ℓ` and float32 sums
//! `Σ C_{s,ℓ} d_re` of all levels from there (in pair order, as the
//! official per-level float32 sums add them). Then, with `S` sources:
//!
//! ```text
//! G_ℓ = n_ℓ ≥ ℓ,   M_geo = G_2 ∨ … ∨ G_S   (dypcd also ORs n_10 ≥ S + 1, never true)
//! dypcd_dtu: D* = (D_r + Σ_ℓ*) / (n_ℓ* + 1),  ℓ* = min{ℓ : G_ℓ}  (ℓ* = S if none)
//! dypcd:     D* = (D_r + Σ_10) / (n_10 + 1)
//! M_photo = U¹ > τ1 ∧ U² > τ2 ∧ U³ > τ3,     M = M_photo ∧ M_geo
//! ```
//!
//! The sum `D_r + Σ` is float32 and the division float64, as the official
//! float32-array / int32-array division promotes. Comparisons of float32
//! quantities (`Δd`, `ρ`, `û`, `U`) are made in float32 against the threshold
//! rounded to float32, as NumPy compares a float32 array with a Python float;
//! `dist` is compared in float64.

use super::reproject::{MapRef, PairGeometry};

/// Highest level of the dynamic check (SPEC §9.2/§9.3 define ℓ = 2 … 10).
pub const MAX_LEVEL: usize = 10;
/// Number of levels `ℓ = 2 … 10`.
pub const LEVELS: usize = MAX_LEVEL - 1;

/// Per-level thresholds of one reference view.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LevelTests {
    /// Reprojection distance bound (px) per level `κ = ℓ − 2`, compared in f64.
    pub dist: [f64; LEVELS],
    /// Depth bound per level: absolute `Δd` (dypcd_dtu, scene units) or relative `ρ` (dypcd),
    /// already rounded to f32.
    pub depth: [f32; LEVELS],
    /// `true`: `depth` bounds `ρ = Δd / D_r` (dypcd); `false`: `Δd` (dypcd_dtu).
    pub relative: bool,
    /// Source-confidence bound `û >` (dypcd_dtu), f32; `None` for dypcd.
    pub src_conf: Option<f32>,
    /// `true`: the fused depth uses the strictest passed level (dypcd_dtu);
    /// `false`: the loosest level 10 (dypcd).
    pub strictest_average: bool,
    /// Photometric bounds `(τ1, τ2, τ3)` on stages 1, 2, 3, rounded to f32.
    pub conf: [f32; 3],
}

/// Inputs of one view: depth and final confidence at `height × width`.
#[derive(Debug, Clone, Copy)]
pub struct ViewMaps<'a> {
    pub depth: MapRef<'a>,
    pub conf: MapRef<'a>,
}

/// The three masks and the fused depth of a reference view (row-major).
#[derive(Debug, Clone, PartialEq)]
pub struct ViewFilter {
    pub photo: Vec<bool>,
    pub geo: Vec<bool>,
    /// `photo ∧ geo`.
    pub keep: Vec<bool>,
    /// `D*` (only meaningful where `geo`).
    pub fused: Vec<f64>,
}

/// Runs the filter on reference `reference` (its three confidences
/// `conf_stages = [U¹, U², U³]`) against `sources` (maps and pair geometry
/// in pair.txt order). `sources.len()` must be in `1 ..= 10`.
pub fn filter_view(
    reference: MapRef<'_>,
    conf_stages: [MapRef<'_>; 3],
    sources: &[(ViewMaps<'_>, PairGeometry)],
    tests: &LevelTests,
) -> ViewFilter {
    let (h, w) = (reference.height, reference.width);
    let n = h * w;
    let s_count = sources.len();
    // Levels ℓ = 2 … S take part in M_geo (κ = 0 … S − 2).
    let geo_levels = s_count.saturating_sub(1).min(LEVELS);
    let mut out = ViewFilter {
        photo: vec![false; n],
        geo: vec![false; n],
        keep: vec![false; n],
        fused: vec![0.0; n],
    };
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            let d = reference.data[i];
            let photo = conf_stages[0].data[i] > tests.conf[0]
                && conf_stages[1].data[i] > tests.conf[1]
                && conf_stages[2].data[i] > tests.conf[2];
            let mut counts = [0u32; LEVELS];
            let mut sums = [0.0f32; LEVELS];
            for (maps, geometry) in sources {
                let conf = tests.src_conf.map(|bound| (maps.conf, bound));
                let Some(r) = geometry.reproject(x, y, d, maps.depth, conf) else {
                    continue; // û > 0.15 failed: no level accepts this source
                };
                let diff = (r.depth - d).abs();
                let value = if tests.relative { diff / d } else { diff };
                let Some(first) =
                    (0..LEVELS).find(|&k| r.dist < tests.dist[k] && value < tests.depth[k])
                else {
                    continue;
                };
                for k in first..LEVELS {
                    counts[k] += 1;
                    sums[k] += r.depth;
                }
            }
            let passed = (0..geo_levels).find(|&k| counts[k] >= k as u32 + 2);
            // The official `n_10 >= S + 1` (never true: at most S sources count).
            let never = counts[LEVELS - 1] > s_count as u32;
            let geo = passed.is_some() || (!tests.strictest_average && never);
            let level = if tests.strictest_average {
                passed.unwrap_or(geo_levels.max(1) - 1)
            } else {
                LEVELS - 1
            };
            out.fused[i] = (sums[level] + d) as f64 / (counts[level] + 1) as f64;
            out.photo[i] = photo;
            out.geo[i] = geo;
            out.keep[i] = photo && geo;
        }
    }
    out
}
