//! Spatial indices for point clouds: a spatial hash grid (fixed-radius
//! neighbourhoods: voxel de-duplication, voxel averaging, the DTU
//! stochastic thinning) and a k-d tree for capped nearest-neighbour queries.
//!
//! Why two: the grid answers "all points within r" in 27 cells of size r,
//! exact and fast when r is the spacing of interest. Nearest-neighbour
//! distances up to a cap of 20 mm on clouds spaced 0.2 mm would need a
//! cell per spacing and up to (2·100 + 1)³ cells for a point far from the
//! cloud; the k-d tree's bounding boxes prune such points in O(log N).
//! Both have naive twins in the tests.

use std::collections::HashMap;

/// Integer cell of `p` on a grid of cell size `size` (`⌊p / size⌋` per axis).
#[inline]
pub fn voxel_key(p: [f32; 3], size: f64) -> [i64; 3] {
    p.map(|v| (v as f64 / size).floor() as i64)
}

/// The index of the first point of every occupied voxel, in input order.
pub fn voxel_first(points: &[[f32; 3]], size: f64) -> Vec<usize> {
    let mut seen = std::collections::HashSet::with_capacity(points.len() / 2);
    (0..points.len())
        .filter(|&i| seen.insert(voxel_key(points[i], size)))
        .collect()
}

/// Voxel averaging (as Open3D's `voxel_down_sample`): the mean of the
/// points of each occupied voxel (f64 sums), voxels in order of first occupation.
pub fn voxel_mean(points: &[[f32; 3]], size: f64) -> Vec<[f32; 3]> {
    let mut slot: HashMap<[i64; 3], usize> = HashMap::with_capacity(points.len() / 2);
    let mut sums: Vec<([f64; 3], u64)> = Vec::new();
    for p in points {
        let next = sums.len();
        let i = *slot.entry(voxel_key(*p, size)).or_insert(next);
        if i == next {
            sums.push(([0.0; 3], 0));
        }
        let s = &mut sums[i];
        for (sum, v) in s.0.iter_mut().zip(p) {
            *sum += *v as f64;
        }
        s.1 += 1;
    }
    sums.iter()
        .map(|(s, n)| s.map(|v| (v / *n as f64) as f32))
        .collect()
}

/// A spatial hash grid: point indices bucketed by [`voxel_key`] of size `cell`.
pub struct HashGrid {
    cell: f64,
    /// Cell → range into `order`.
    cells: HashMap<[i64; 3], (usize, usize)>,
    order: Vec<usize>,
}

impl HashGrid {
    /// Buckets `points` (counting sort by cell, so each cell is one slice of
    /// `order`; cells laid out in order of first occurrence).
    pub fn new(points: &[[f32; 3]], cell: f64) -> HashGrid {
        let keys: Vec<[i64; 3]> = points.iter().map(|&p| voxel_key(p, cell)).collect();
        let mut cells: HashMap<[i64; 3], (usize, usize)> = HashMap::new();
        for k in &keys {
            cells.entry(*k).or_insert((0, 0)).1 += 1;
        }
        // (start, count) → (start, end) with starts in first-occurrence order;
        // `next` is each cell's fill position.
        let mut next: HashMap<[i64; 3], usize> = HashMap::with_capacity(cells.len());
        let mut start = 0;
        for k in &keys {
            if let Some(range) = cells.get_mut(k) {
                if !next.contains_key(k) {
                    next.insert(*k, start);
                    *range = (start, start + range.1);
                    start = range.1;
                }
            }
        }
        let mut order = vec![0usize; points.len()];
        for (i, k) in keys.iter().enumerate() {
            if let Some(slot) = next.get_mut(k) {
                order[*slot] = i;
                *slot += 1;
            }
        }
        HashGrid { cell, cells, order }
    }

    /// Calls `f(index)` for every point in the 27 cells around `p` (a
    /// superset of the points within `cell` of `p`).
    pub fn for_each_near(&self, p: [f32; 3], mut f: impl FnMut(usize)) {
        let k = voxel_key(p, self.cell);
        for dz in -1..=1 {
            for dy in -1..=1 {
                for dx in -1..=1 {
                    if let Some(&(a, b)) = self.cells.get(&[k[0] + dx, k[1] + dy, k[2] + dz]) {
                        self.order[a..b].iter().for_each(|&i| f(i));
                    }
                }
            }
        }
    }
}

#[inline]
fn dist2(a: [f32; 3], b: [f32; 3]) -> f64 {
    let d = [0, 1, 2].map(|i| a[i] as f64 - b[i] as f64);
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// DTU's stochastic thinning (SPEC §11.1 step 1): visit the points in the
/// order `visit` (a permutation); keep a point unless an earlier kept point
/// removed it, and remove all others within `radius` of a kept point.
/// Returns the kept indices in visiting order.
pub fn thin(points: &[[f32; 3]], radius: f64, visit: &[usize]) -> Vec<usize> {
    let grid = HashGrid::new(points, radius);
    let r2 = radius * radius;
    let mut removed = vec![false; points.len()];
    let mut kept = Vec::new();
    for &i in visit {
        if removed[i] {
            continue;
        }
        kept.push(i);
        removed[i] = true;
        grid.for_each_near(points[i], |j| {
            if dist2(points[i], points[j]) < r2 {
                removed[j] = true;
            }
        });
    }
    kept
}

const LEAF: usize = 16;

struct Node {
    lo: [f32; 3],
    hi: [f32; 3],
    /// Children node indices, or `None` for a leaf.
    children: Option<(u32, u32)>,
    start: u32,
    end: u32,
}

/// A static k-d tree (median splits on the widest axis, leaves of ≤ 16
/// points, a bounding box per node) for nearest-neighbour queries with a cap.
pub struct KdTree {
    points: Vec<[f32; 3]>,
    /// `points[i]` is input point `index[i]`.
    index: Vec<u32>,
    nodes: Vec<Node>,
}

impl KdTree {
    /// Builds the tree (copies the points in tree order).
    pub fn new(points: &[[f32; 3]]) -> KdTree {
        let mut index: Vec<u32> = (0..points.len() as u32).collect();
        let mut nodes = Vec::new();
        if !points.is_empty() {
            build(points, &mut index, 0, points.len(), &mut nodes);
        }
        let ordered = index.iter().map(|&i| points[i as usize]).collect();
        KdTree {
            points: ordered,
            index,
            nodes,
        }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// The nearest point to `q` strictly closer than `cap`: `(distance, input index)`.
    pub fn nearest(&self, q: [f32; 3], cap: f64) -> Option<(f64, usize)> {
        if self.nodes.is_empty() {
            return None;
        }
        let mut best = cap * cap;
        let mut found: Option<usize> = None;
        let mut stack: Vec<u32> = Vec::with_capacity(64);
        stack.push(0);
        while let Some(n) = stack.pop() {
            let node = &self.nodes[n as usize];
            if box_dist2(node, q) >= best {
                continue;
            }
            match node.children {
                None => {
                    for i in node.start as usize..node.end as usize {
                        let d = dist2(self.points[i], q);
                        if d < best {
                            best = d;
                            found = Some(i);
                        }
                    }
                }
                Some((a, b)) => {
                    // Visit the nearer child first (pushed last).
                    let (da, db) = (
                        box_dist2(&self.nodes[a as usize], q),
                        box_dist2(&self.nodes[b as usize], q),
                    );
                    if da <= db {
                        stack.push(b);
                        stack.push(a);
                    } else {
                        stack.push(a);
                        stack.push(b);
                    }
                }
            }
        }
        found.map(|i| (best.sqrt(), self.index[i] as usize))
    }
}

fn box_dist2(node: &Node, q: [f32; 3]) -> f64 {
    let mut s = 0.0;
    for (a, &v) in q.iter().enumerate() {
        let v = v as f64;
        let d = if v < node.lo[a] as f64 {
            node.lo[a] as f64 - v
        } else if v > node.hi[a] as f64 {
            v - node.hi[a] as f64
        } else {
            0.0
        };
        s += d * d;
    }
    s
}

fn build(
    points: &[[f32; 3]],
    index: &mut [u32],
    start: usize,
    end: usize,
    nodes: &mut Vec<Node>,
) -> u32 {
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    for &i in &index[start..end] {
        let p = points[i as usize];
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    let id = nodes.len() as u32;
    nodes.push(Node {
        lo,
        hi,
        children: None,
        start: start as u32,
        end: end as u32,
    });
    if end - start > LEAF {
        let axis = (0..3)
            .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
            .unwrap_or(0);
        let mid = (start + end) / 2;
        index[start..end].select_nth_unstable_by(mid - start, |&a, &b| {
            points[a as usize][axis].total_cmp(&points[b as usize][axis])
        });
        let left = build(points, index, start, mid, nodes);
        let right = build(points, index, mid, end, nodes);
        nodes[id as usize].children = Some((left, right));
    }
    id
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn cloud(n: usize, seed: u64, scale: f32) -> Vec<[f32; 3]> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        (0..n)
            .map(|_| [0; 3].map(|_: i32| rng.gen_range(-scale..scale)))
            .collect()
    }

    /// Naive twin of [`KdTree::nearest`].
    fn brute(points: &[[f32; 3]], q: [f32; 3], cap: f64) -> Option<(f64, usize)> {
        let mut best: Option<(f64, usize)> = None;
        for (i, p) in points.iter().enumerate() {
            let d = dist2(*p, q).sqrt();
            if d < cap && best.is_none_or(|(b, _)| d < b) {
                best = Some((d, i));
            }
        }
        best
    }

    #[test]
    fn kd_tree_equals_brute_force_on_random_clouds() {
        for (n, seed) in [(0usize, 1u64), (1, 2), (17, 3), (1000, 4), (5000, 5)] {
            let pts = cloud(n, seed, 10.0);
            let tree = KdTree::new(&pts);
            let queries = cloud(300, seed + 100, 14.0);
            for cap in [0.5, 2.0, 100.0] {
                for &q in &queries {
                    let a = tree.nearest(q, cap);
                    let b = brute(&pts, q, cap);
                    match (a, b) {
                        (None, None) => {}
                        (Some((da, _)), Some((db, _))) => assert!((da - db).abs() < 1e-12),
                        _ => panic!("{a:?} vs {b:?} for {q:?}, cap {cap}"),
                    }
                }
            }
        }
    }

    #[test]
    fn thinning_keeps_no_two_points_closer_than_the_radius() {
        let pts = cloud(3000, 9, 3.0);
        let visit: Vec<usize> = (0..pts.len()).rev().collect();
        let kept = thin(&pts, 0.4, &visit);
        for (a, &i) in kept.iter().enumerate() {
            for &j in &kept[a + 1..] {
                assert!(dist2(pts[i], pts[j]) >= 0.16);
            }
        }
        // Every removed point lies within the radius of a kept one.
        for i in 0..pts.len() {
            assert!(kept.iter().any(|&k| dist2(pts[i], pts[k]) < 0.16 || k == i));
        }
    }

    #[test]
    fn voxels_deduplicate_and_average() {
        let pts = [
            [0.1, 0.1, 0.1],
            [0.2, 0.3, 0.1],
            [1.5, 0.0, 0.0],
            [0.4, 0.4, 0.4],
        ];
        assert_eq!(voxel_first(&pts, 1.0), vec![0, 2]);
        let m = voxel_mean(&pts, 1.0);
        assert_eq!(m.len(), 2);
        assert!((m[0][0] - 0.7 / 3.0).abs() < 1e-6);
        assert_eq!(m[1], [1.5, 0.0, 0.0]);
    }
}
