//! Internal machinery shared by the kernels: the rayon work splitter and the
//! strided walker behind broadcasting, `broadcast_to`, `permute` and `repeat`.
//!
//! Work is split into chunks of a *fixed* size (never "one per thread"), so a
//! kernel produces bit-identical results whatever the number of threads.

use crate::Element;
use rayon::prelude::*;

/// Below this many elements of work a kernel stays serial: rayon's fork/join
/// costs more than it saves on small tensors.
pub(crate) const PARALLEL_MIN_WORK: usize = 32 * 1024;

/// The amount of work (elements touched) in one parallel chunk.
const CHUNK_WORK: usize = 16 * 1024;

/// Fills `out` chunk by chunk: `fill(start, chunk)` writes `out[start..start + chunk.len()]`.
///
/// `work_per_item` is how many input elements one output element costs (1 for
/// elementwise maps, the axis length for reductions); the split is parallel
/// when `out.len() * work_per_item >= PARALLEL_MIN_WORK`.
pub(crate) fn fill_chunks<T, F>(out: &mut [T], work_per_item: usize, fill: F)
where
    T: Send,
    F: Fn(usize, &mut [T]) + Sync + Send,
{
    let work_per_item = work_per_item.max(1);
    if out.len().saturating_mul(work_per_item) < PARALLEL_MIN_WORK {
        fill(0, out);
        return;
    }
    let chunk_len = (CHUNK_WORK / work_per_item).max(1);
    out.par_chunks_mut(chunk_len)
        .enumerate()
        .for_each(|(chunk, slice)| fill(chunk * chunk_len, slice));
}

/// Fills `out`, viewed as rows of `row_len` elements, row by row:
/// `fill_row(r, row)` writes row `r`. Parallel over groups of whole rows when
/// the output is large.
pub(crate) fn fill_rows<T, F>(out: &mut [T], row_len: usize, fill_row: F)
where
    T: Send,
    F: Fn(usize, &mut [T]) + Sync + Send,
{
    if row_len == 0 {
        return;
    }
    let rows_per_chunk = (CHUNK_WORK / row_len).max(1);
    let fill_group = |group: usize, slice: &mut [T]| {
        for (r, row) in slice.chunks_mut(row_len).enumerate() {
            fill_row(group * rows_per_chunk + r, row);
        }
    };
    if out.len() < PARALLEL_MIN_WORK {
        fill_group(0, out);
    } else {
        out.par_chunks_mut(rows_per_chunk * row_len)
            .enumerate()
            .for_each(|(group, slice)| fill_group(group, slice));
    }
}

/// Fills `out`, viewed as rows of `row_len` elements, piece by piece:
/// `fill_piece(row, col, piece)` writes `out[row · row_len + col ..][..piece.len()]`.
/// Unlike [`fill_rows`], long rows are cut across tasks, so even a single
/// huge row (`B = 1` copies) runs in parallel.
pub(crate) fn fill_row_pieces<T, F>(out: &mut [T], row_len: usize, fill_piece: F)
where
    T: Send,
    F: Fn(usize, usize, &mut [T]) + Sync + Send,
{
    if row_len == 0 {
        return;
    }
    let blocks = AxisBlocks {
        outer: out.len() / row_len,
        len: 1,
        inner: row_len,
    };
    for_each_reduced_segment(out, blocks, fill_piece);
}

/// Row-major strides of `shape` as seen from the broadcast shape `out_shape`:
/// axes missing on the left or of size 1 get stride 0. The caller has checked
/// that `shape` broadcasts to `out_shape`.
pub(crate) fn broadcast_strides(shape: &[usize], out_shape: &[usize]) -> Vec<usize> {
    let own = crate::shape::strides(shape);
    let pad = out_shape.len() - shape.len();
    (0..out_shape.len())
        .map(|d| {
            if d < pad || shape[d - pad] == 1 {
                0
            } else {
                own[d - pad]
            }
        })
        .collect()
}

/// A walk over a row-major output of some shape, reading `N` operands through
/// arbitrary strides. Axes of size 1 are dropped and neighbouring axes that are
/// contiguous for every operand are merged, so the inner loop is as long as
/// possible (`[B, C, H, W] + [1, C, 1, 1]` walks as `[B, C, H·W]`).
pub(crate) struct StridedWalk<const N: usize> {
    /// Coalesced output shape; never empty (a scalar walks as `[1]`).
    shape: Vec<usize>,
    /// `strides[d][k]`: stride of operand `k` along coalesced axis `d`.
    strides: Vec<[usize; N]>,
}

impl<const N: usize> StridedWalk<N> {
    /// `strides[k]` are operand `k`'s strides along each axis of `shape`.
    pub(crate) fn new(shape: &[usize], strides: [&[usize]; N]) -> Self {
        let mut dims: Vec<(usize, [usize; N])> = Vec::with_capacity(shape.len());
        for (d, &n) in shape.iter().enumerate() {
            if n == 1 {
                continue;
            }
            let s: [usize; N] = std::array::from_fn(|k| strides[k][d]);
            if let Some((prev_n, prev_s)) = dims.last_mut() {
                // The previous (outer) axis folds into this one when stepping it
                // once equals stepping this one `n` times, for every operand.
                if (0..N).all(|k| prev_s[k] == s[k] * n) {
                    *prev_n *= n;
                    *prev_s = s;
                    continue;
                }
            }
            dims.push((n, s));
        }
        if dims.is_empty() {
            dims.push((1, [0; N]));
        }
        StridedWalk {
            shape: dims.iter().map(|d| d.0).collect(),
            strides: dims.iter().map(|d| d.1).collect(),
        }
    }

    /// The operands' strides along the innermost (run) axis.
    pub(crate) fn inner_strides(&self) -> [usize; N] {
        *self.strides.last().expect("walk has at least one axis")
    }

    /// Calls `run(pos, len, offsets)` for the output positions `start..end`, in
    /// order, cut into runs along the innermost axis: output elements
    /// `pos..pos + len` read operand `k` at `offsets[k] + j · inner_strides()[k]`.
    pub(crate) fn for_each_run(
        &self,
        start: usize,
        end: usize,
        mut run: impl FnMut(usize, usize, [usize; N]),
    ) {
        if start >= end {
            return;
        }
        let rank = self.shape.len();
        let inner_len = self.shape[rank - 1];
        let inner = self.strides[rank - 1];
        // Multi-index of the starting row (all axes but the innermost).
        let mut row = start / inner_len;
        let mut col = start % inner_len;
        let mut index = vec![0usize; rank - 1];
        let mut base = [0usize; N];
        for d in (0..rank - 1).rev() {
            index[d] = row % self.shape[d];
            row /= self.shape[d];
            for (b, s) in base.iter_mut().zip(self.strides[d]) {
                *b += index[d] * s;
            }
        }
        let mut pos = start;
        while pos < end {
            let len = (inner_len - col).min(end - pos);
            run(pos, len, std::array::from_fn(|k| base[k] + col * inner[k]));
            pos += len;
            col = 0;
            // Odometer step to the next row.
            for d in (0..rank - 1).rev() {
                index[d] += 1;
                for (b, s) in base.iter_mut().zip(self.strides[d]) {
                    *b += s;
                }
                if index[d] < self.shape[d] {
                    break;
                }
                for (b, s) in base.iter_mut().zip(self.strides[d]) {
                    *b -= s * self.shape[d];
                }
                index[d] = 0;
            }
        }
    }
}

/// Copies `src` read through `src_strides` into a new row-major buffer of
/// `out_shape` (the core of `broadcast_to`, `permute` and `repeat`).
pub(crate) fn strided_copy<T: Copy + Send + Sync>(
    src: &[T],
    out_shape: &[usize],
    src_strides: &[usize],
) -> Vec<T> {
    let total = crate::shape::numel(out_shape);
    if total == 0 {
        return Vec::new();
    }
    let walk = StridedWalk::new(out_shape, [src_strides]);
    let [step] = walk.inner_strides();
    let mut out = vec![src[0]; total];
    fill_chunks(&mut out, 1, |start, chunk| {
        walk.for_each_run(start, start + chunk.len(), |pos, len, [offset]| {
            let dst = &mut chunk[pos - start..pos - start + len];
            match step {
                1 => dst.copy_from_slice(&src[offset..offset + len]),
                0 => dst.fill(src[offset]),
                _ => {
                    for (j, d) in dst.iter_mut().enumerate() {
                        *d = src[offset + j * step];
                    }
                }
            }
        });
    });
    out
}

/// `[outer, len, inner]`: the three blocks a tensor splits into around one axis
/// (or a run of adjacent axes). Every axis kernel iterates these blocks instead
/// of computing a multi-index per element.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct AxisBlocks {
    pub outer: usize,
    pub len: usize,
    pub inner: usize,
}

impl AxisBlocks {
    /// Blocks around the axes `first..=last` of `shape`.
    pub(crate) fn around(shape: &[usize], first: usize, last: usize) -> Self {
        AxisBlocks {
            outer: shape[..first].iter().product(),
            len: shape[first..=last].iter().product(),
            inner: shape[last + 1..].iter().product(),
        }
    }
}

/// Calls `segment(o, i0, out_segment)` over the `[outer, inner]` output of an
/// axis reduction, where `out_segment` is `out[o·inner + i0 ..][..n]`, a piece of
/// one outer row. Parallel over fixed-size chunks when the work (`out.len() ·
/// len`) is large, which also splits a single huge row (`outer = 1`).
pub(crate) fn for_each_reduced_segment<T, F>(out: &mut [T], blocks: AxisBlocks, segment: F)
where
    T: Send,
    F: Fn(usize, usize, &mut [T]) + Sync + Send,
{
    let inner = blocks.inner;
    if inner == 0 {
        return;
    }
    fill_chunks(out, blocks.len, |start, chunk| {
        let end = start + chunk.len();
        let mut pos = start;
        while pos < end {
            let (o, i0) = (pos / inner, pos % inner);
            let n = (inner - i0).min(end - pos);
            segment(o, i0, &mut chunk[pos - start..pos - start + n]);
            pos += n;
        }
    });
}

/// Most partial accumulators a fixed-order parallel reduction keeps: enough
/// tasks to balance a few threads, few enough that combining them is cheap.
pub(crate) const REDUCE_GROUPS: usize = 16;

/// A parallel fold over `0..n` whose result does not depend on scheduling:
/// the range is cut into `min(n, REDUCE_GROUPS)` contiguous groups (a count
/// that depends on `n` alone, never on the thread count or on timing), each
/// group folds its items in index order into its own `init()` accumulator, and
/// the accumulators come back in group order. Combine them in that order (e.g.
/// [`sum_partials`]) and the result is bit-identical on any pool.
/// `scratch()` makes working memory that `fold` may overwrite freely (it must
/// not carry values from one item to the next); it is made once per rayon
/// split, not once per group.
///
/// rayon's `fold` + `reduce` is not deterministic: its splits follow work
/// stealing, so the grouping of the floating-point additions changes from run
/// to run and with the thread count.
pub(crate) fn fold_groups<S, A, M, I, F>(n: usize, scratch: M, init: I, fold: F) -> Vec<A>
where
    A: Send,
    M: Fn() -> S + Sync + Send,
    I: Fn() -> A + Sync + Send,
    F: Fn(&mut S, &mut A, usize) + Sync + Send,
{
    let groups = n.clamp(1, REDUCE_GROUPS);
    (0..groups)
        .into_par_iter()
        .map_init(scratch, |scratch, g| {
            let mut acc = init();
            for i in g * n / groups..(g + 1) * n / groups {
                fold(scratch, &mut acc, i);
            }
            acc
        })
        .collect()
}

/// `Σ_g partials[g]`, elementwise, adding the partials in index order
/// (`((p₀ + p₁) + p₂) + …` for every element), parallel over elements.
/// Every partial must have the same length. Empty input gives an empty vector.
pub(crate) fn sum_partials<T: Element>(mut partials: Vec<Vec<T>>) -> Vec<T> {
    if partials.len() <= 1 {
        return partials.pop().unwrap_or_default();
    }
    let rest = partials.split_off(1);
    let mut total = partials.pop().unwrap_or_default();
    fill_chunks(&mut total, rest.len(), |start, chunk| {
        let end = start + chunk.len();
        for p in &rest {
            for (t, &v) in chunk.iter_mut().zip(&p[start..end]) {
                *t += v;
            }
        }
    });
    total
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn walk_coalesces_and_visits_every_position_in_order() {
        // [2, 3, 4] + [1, 3, 1]: operand 1 repeats along axes 0 and 2.
        let walk = StridedWalk::new(&[2, 3, 4], [&[12, 4, 1], &[0, 1, 0]]);
        let mut seen = Vec::new();
        walk.for_each_run(5, 19, |pos, len, [a, b]| {
            let [sa, sb] = walk.inner_strides();
            for j in 0..len {
                seen.push((pos + j, a + j * sa, b + j * sb));
            }
        });
        let expected: Vec<_> = (5..19).map(|p| (p, p, (p / 4) % 3)).collect();
        assert_eq!(seen, expected);
    }

    #[test]
    fn contiguous_operands_merge_into_one_axis() {
        let walk = StridedWalk::new(&[2, 1, 3, 4], [&[12, 12, 4, 1], &[12, 12, 4, 1]]);
        assert_eq!(walk.shape, vec![24]);
        let scalar = StridedWalk::new(&[], [&[]]);
        assert_eq!(scalar.shape, vec![1]);
    }

    #[test]
    fn strided_copy_transposes() {
        let src: Vec<i32> = (0..6).collect(); // [2, 3]
        assert_eq!(strided_copy(&src, &[3, 2], &[1, 3]), vec![0, 3, 1, 4, 2, 5]);
    }
}
