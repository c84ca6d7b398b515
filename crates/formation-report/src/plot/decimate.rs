//! Thinning long series for drawing: every point kept is a recorded row.

/// Keeps about `max_points` of the rows `(t[k], y[k])` (at most two more): per
/// bucket of consecutive rows, the first non-finite row (so lines break there)
/// and the rows of the minimum and maximum, plus the very first and last rows,
/// in row order. Every point is a recorded row.
pub fn decimate(t: &[f64], y: &[f64], max_points: usize) -> Vec<(f64, f64)> {
    let n = t.len().min(y.len());
    if n <= max_points {
        return (0..n).map(|k| (t[k], y[k])).collect();
    }
    let buckets = (max_points / 3).max(1);
    let mut out = Vec::with_capacity(3 * buckets);
    for b in 0..buckets {
        let (lo, hi) = (b * n / buckets, (b + 1) * n / buckets);
        if lo >= hi {
            continue;
        }
        let (mut kmin, mut kmax, mut knan) = (None::<usize>, None::<usize>, None::<usize>);
        for k in lo..hi {
            let v = y[k];
            if !v.is_finite() {
                knan.get_or_insert(k);
                continue;
            }
            if kmin.is_none_or(|m| v < y[m]) {
                kmin = Some(k);
            }
            if kmax.is_none_or(|m| v > y[m]) {
                kmax = Some(k);
            }
        }
        // The first and last recorded rows always stay, so a curve spans the whole run.
        let ends = [(b == 0).then_some(lo), (b + 1 == buckets).then_some(hi - 1)];
        let mut ks: Vec<usize> = [kmin, kmax, knan].into_iter().chain(ends).flatten().collect();
        ks.sort_unstable();
        ks.dedup();
        out.extend(ks.into_iter().map(|k| (t[k], y[k])));
    }
    out
}

/// Every `stride`-th row of a parametric path and its last row.
pub(super) fn decimate_path(x: &[f64], y: &[f64], max_points: usize) -> Vec<(f64, f64)> {
    let n = x.len().min(y.len());
    let stride = n.div_ceil(max_points.max(2) - 1).max(1);
    let mut out: Vec<(f64, f64)> = (0..n).step_by(stride).map(|k| (x[k], y[k])).collect();
    if n > 0 && (n - 1) % stride != 0 {
        out.push((x[n - 1], y[n - 1]));
    }
    out
}
