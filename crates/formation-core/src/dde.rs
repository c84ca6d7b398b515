//! Fixed-step integrator for delay differential equations with one constant
//! delay, `x'(t) = F(t, x(t), x(t − τ))`, as needed by the delayed agent
//! dynamics of eq. (1).
//!
//! * Times are `t_n = n · h`, computed from the integer step index `n`, so
//!   there is no accumulated floating-point drift.
//! * For `t <= 0` the state is given by an [`InitialHistory`].
//! * Past steps are kept in a bounded ring buffer of grid intervals. Each
//!   interval `[t_n, t_{n+1}]` stores `x_n`, `x_{n+1}`, the derivative at its
//!   start (the *right* derivative, from the right-hand side used on that
//!   step) and the derivative at its end (the *left* derivative, from the
//!   same right-hand side, i.e. the same held input). Delayed values are read
//!   by cubic Hermite interpolation of the interval containing `t − τ`, so the
//!   interpolant is exact (to the interpolation order) across derivative
//!   jumps at grid points: at `t = 0`, where the history meets the solution,
//!   and at zero-order-hold control switches (READING-NOTES item 12).
//! * The right-hand side is passed to every [`DdeSolver::step`] call, so a
//!   caller can hold a different input on each step.
//! * [`DdeSolver::step_staged`] tells the right-hand side, at every
//!   evaluation, which of `t`, `x` and `x(t − τ)` are bit for bit those of
//!   the evaluation before ([`Unchanged`]), so a caller can keep the parts of
//!   its model that do not depend on the held input and reuse them. The
//!   largest share: the end-of-step derivative of step n (stored in the
//!   history) and the first stage of step n + 1 are evaluated at the very
//!   same `(t_{n+1}, x_{n+1}, x(t_{n+1} − τ))`; only the held input differs.

use serde::{Deserialize, Serialize};

/// Largest history the solver agrees to allocate, in `f64` values (about 1 GiB).
pub const MAX_HISTORY_VALUES: usize = 1 << 27;

/// Relative tolerance under which `τ/h` is snapped to the nearest integer, so
/// that a delay that is a whole number of steps (up to rounding, e.g.
/// `0.13 / 0.001`) reads its delayed values exactly at grid points.
const GRID_SNAP_TOL: f64 = 1e-9;

/// How many `f64` values the history of a `dim`-dimensional solver with delay
/// `tau > 0` and step `step` holds (state and derivative at both ends of each
/// of `⌈τ/h⌉ + 2` intervals), to compare with [`MAX_HISTORY_VALUES`] before
/// building one.
pub fn history_values(tau: f64, step: f64, dim: usize) -> f64 {
    (delay_in_steps(tau, step).ceil() + 2.0) * 4.0 * dim as f64
}

/// `τ / h`, snapped to the nearest integer within [`GRID_SNAP_TOL`].
fn delay_in_steps(tau: f64, step: f64) -> f64 {
    let r = tau / step;
    let rr = r.round();
    if (r - rr).abs() <= GRID_SNAP_TOL * rr.max(1.0) {
        rr
    } else {
        r
    }
}

/// One-step method used by [`DdeSolver`] (and by the plant's integration of eq. (1)).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// Classical 4th-order Runge–Kutta (4 right-hand-side evaluations per
    /// step, plus one for the end-of-step derivative kept in the history).
    #[default]
    Rk4,
    /// Explicit (forward) Euler, 1st order (1 evaluation per step, plus one
    /// for the end-of-step derivative kept in the history).
    Euler,
}

/// Errors building a [`DdeSolver`] or reading its history.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DdeError {
    /// The state dimension must be at least 1.
    #[error("state dimension must be at least 1")]
    ZeroDimension,
    /// The initial history has a different dimension than the solver.
    #[error("initial history has dimension {history}, the solver has dimension {dim}")]
    HistoryDimension {
        /// Dimension given to the solver.
        dim: usize,
        /// Dimension reported by the history.
        history: usize,
    },
    /// The step size must be finite and positive.
    #[error("step size must be finite and positive, got {step}")]
    InvalidStep {
        /// The rejected step size.
        step: f64,
    },
    /// The delay must be finite and non-negative.
    #[error("delay must be finite and non-negative, got {tau}")]
    InvalidDelay {
        /// The rejected delay.
        tau: f64,
    },
    /// `0 < τ < h` is not supported: the Runge–Kutta stages would need
    /// delayed values inside the step being computed.
    #[error("delay {tau} is positive but shorter than the step {step}; use tau = 0 or tau >= step")]
    DelayShorterThanStep {
        /// The delay.
        tau: f64,
        /// The step size.
        step: f64,
    },
    /// `τ/h` is so large that the history buffer would be unreasonably big.
    #[error("delay {tau} with step {step} needs a history of {intervals} intervals, too large")]
    HistoryTooLarge {
        /// The delay.
        tau: f64,
        /// The step size.
        step: f64,
        /// Number of intervals that would be needed.
        intervals: f64,
    },
    /// A slice has the wrong length.
    #[error("buffer has length {got}, expected {expected}")]
    BufferLength {
        /// Required length (the solver's dimension).
        expected: usize,
        /// Length given.
        got: usize,
    },
    /// The requested time is not covered by the initial history, the stored
    /// intervals or the current state.
    #[error("time {t} is outside the stored history [{oldest}, {newest}] (and > 0)")]
    OutOfHistory {
        /// Requested time.
        t: f64,
        /// Oldest stored time.
        oldest: f64,
        /// Newest stored time (the current time).
        newest: f64,
    },
}

/// Which arguments of a right-hand-side evaluation are bit for bit those of
/// the previous evaluation by the same solver (see [`DdeSolver::step_staged`]).
///
/// Only the arguments are compared, never the caller's held input: a model
/// may reuse what it computed from an unchanged argument, and must always
/// apply the input it holds now.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Unchanged {
    /// The time `t` is the previous evaluation's.
    pub t: bool,
    /// The state `x` is the previous evaluation's.
    pub x: bool,
    /// The delayed state `x(t − τ)` is the previous evaluation's.
    pub delayed: bool,
}

impl Unchanged {
    /// Nothing is known to be shared (the first evaluation, or after a
    /// [`DdeSolver::step`] with a plain closure).
    pub const NONE: Unchanged = Unchanged { t: false, x: false, delayed: false };
    /// Every argument is the previous evaluation's.
    pub const ALL: Unchanged = Unchanged { t: true, x: true, delayed: true };
}

/// A right-hand side `F(t, x, x(t − τ))` that is told what it shares with the
/// evaluation before ([`DdeSolver::step_staged`]).
pub trait StagedRhs {
    /// Writes `F(t, x, xd)` into `dx`. `unchanged` says which of `t`, `x`
    /// and `xd` equal, bit for bit, the arguments of the previous call made
    /// by the same solver (possibly during the previous step); whatever the
    /// implementation keeps from that call (in storage that outlives one
    /// step) it may reuse for those arguments. The result must be the same
    /// bits as a fresh evaluation.
    fn eval(&mut self, t: f64, x: &[f64], xd: &[f64], unchanged: Unchanged, dx: &mut [f64]);
}

/// A plain closure as a [`StagedRhs`] that never reuses anything.
struct Fresh<'a, F>(&'a mut F);

impl<F: FnMut(f64, &[f64], &[f64], &mut [f64])> StagedRhs for Fresh<'_, F> {
    #[inline(always)]
    fn eval(&mut self, t: f64, x: &[f64], xd: &[f64], _unchanged: Unchanged, dx: &mut [f64]) {
        (self.0)(t, x, xd, dx)
    }
}

/// The state on `t <= 0`, needed by a delay equation before its solution exists.
pub trait InitialHistory {
    /// Writes the state `x(t)` and its derivative `x'(t)` for `t <= 0`.
    /// `x` and `dx` have the solver's dimension.
    fn eval(&self, t: f64, x: &mut [f64], dx: &mut [f64]);

    /// Dimension of the history, when known; checked by [`DdeSolver::new`].
    fn dim(&self) -> Option<usize> {
        None
    }
}

/// Constant history `x(t) = x0`, `x'(t) = 0` for `t <= 0` (Example 2: the
/// history before the start is the initial state).
#[derive(Debug, Clone, PartialEq)]
pub struct ConstantHistory {
    x0: Vec<f64>,
}

impl ConstantHistory {
    /// History equal to `x0` for all `t <= 0`.
    pub fn new(x0: Vec<f64>) -> Self {
        Self { x0 }
    }

    /// The constant value.
    pub fn value(&self) -> &[f64] {
        &self.x0
    }
}

impl InitialHistory for ConstantHistory {
    fn eval(&self, _t: f64, x: &mut [f64], dx: &mut [f64]) {
        x.copy_from_slice(&self.x0);
        dx.fill(0.0);
    }

    fn dim(&self) -> Option<usize> {
        Some(self.x0.len())
    }
}

/// Fixed-step solver of `x'(t) = F(t, x(t), x(t − τ))` with a constant delay
/// `τ >= 0` (`τ = 0` or `τ >= h`), Runge–Kutta 4 or Euler, and a bounded,
/// Hermite-interpolated history.
///
/// Memory is `(ceil(τ/h) + 2) · 4 · dim` values for the history plus
/// `10 · dim` of state and scratch, all allocated in [`DdeSolver::new`];
/// [`DdeSolver::step`] does not allocate. State dimensions 2, 4 and 6 (an
/// agent `[p; v]` in 1-D, 2-D, 3-D) run a code path specialized at compile
/// time; other dimensions a generic one.
#[derive(Debug, Clone)]
pub struct DdeSolver<H: InitialHistory = ConstantHistory> {
    dim: usize,
    h: f64,
    tau: f64,
    /// `τ/h`, snapped to an integer when within [`GRID_SNAP_TOL`].
    r: f64,
    method: Method,
    history: H,
    /// Step index n of the current state (t = (n0 + n) h).
    n: u64,
    /// Grid steps before the solver's own start ([`DdeSolver::starting_at`]).
    n0: u64,
    /// `[x | tmp | k1 | k2 | k3 | k4 | xd0 | xd_mid | xd1 | hist_dx]`, each
    /// `dim` long: one allocation, so one agent's working set is contiguous.
    buf: Vec<f64>,
    /// Ring of `cap` intervals, each `[x_start, x_end, d_start, d_end]`.
    ring: Vec<f64>,
    cap: usize,
    /// Slot the current step's interval will be written to (`n mod cap`).
    write_slot: usize,
    /// Whether `xd0` already holds `x(t_n − τ)` (from the previous step's
    /// end value).
    xd0_ready: bool,
    /// Whether `xd0, xd_mid, xd1` hold the delayed values of step `n`.
    prepared: bool,
    /// Whether the last right-hand-side evaluation was the end-of-step
    /// derivative of a [`DdeSolver::step_staged`] call, at exactly the
    /// arguments of the next step's first stage.
    end_shared: bool,
}

/// Cubic Hermite basis on `[0, 1]`: weights of `x0, h·d0, x1, h·d1`.
#[inline]
fn hermite_basis(theta: f64) -> [f64; 4] {
    let t2 = theta * theta;
    let t3 = t2 * theta;
    [2.0 * t3 - 3.0 * t2 + 1.0, t3 - 2.0 * t2 + theta, -2.0 * t3 + 3.0 * t2, t3 - t2]
}

/// Derivatives of [`hermite_basis`] with respect to `theta`.
#[inline]
fn hermite_basis_deriv(theta: f64) -> [f64; 4] {
    let t2 = theta * theta;
    [6.0 * t2 - 6.0 * theta, 3.0 * t2 - 4.0 * theta + 1.0, -6.0 * t2 + 6.0 * theta, 3.0 * t2 - 2.0 * theta]
}

/// Read-only view of the stored history used to evaluate delayed values
/// while the solver's scratch is borrowed mutably.
struct HistoryView<'a, H> {
    dim: usize,
    h: f64,
    n: u64,
    ring: &'a [f64],
    cap: usize,
    write_slot: usize,
    history: &'a H,
}

impl<'a, H: InitialHistory> HistoryView<'a, H> {
    /// The interval `j` (`n − cap <= j < n`) as `[x_start, x_end, d_start, d_end]`.
    #[inline]
    fn interval(&self, j: u64, d: usize) -> &'a [f64] {
        // back in 1..=cap, guaranteed by the callers.
        let back = (self.n - j) as usize;
        let slot = if self.write_slot >= back { self.write_slot - back } else { self.write_slot + self.cap - back };
        &self.ring[slot * 4 * d..(slot + 1) * 4 * d]
    }

    /// `x` at grid position `s` (time `s · h`), `s <= n`, for the solver's
    /// own delayed reads: history for `s <= 0`, else Hermite interpolation.
    /// `s` never lies before the oldest stored interval (ensured by `cap`).
    /// `D` is the dimension when known at compile time, else 0.
    #[inline(always)]
    fn value_at_grid<const D: usize>(&self, s: f64, out: &mut [f64], scratch_dx: &mut [f64]) {
        let d = if D == 0 { self.dim } else { D };
        let out = &mut out[..d];
        if s <= 0.0 {
            self.history.eval(s * self.h, out, &mut scratch_dx[..d]);
            return;
        }
        // s > 0: truncation is floor.
        let mut jj = s as u64;
        if jj >= self.n {
            // s == n exactly (τ == h at the end of a step): end of the last interval.
            jj = self.n - 1;
        }
        let mut theta = s - jj as f64;
        let oldest = self.n.saturating_sub(self.cap as u64);
        if jj < oldest {
            // Cannot happen with cap = ceil(τ/h) + 2; stay defined anyway.
            jj = oldest;
            theta = 0.0;
        }
        let iv = self.interval(jj, d);
        let [b0, b1, b2, b3] = hermite_basis(theta);
        let (b1, b3) = (b1 * self.h, b3 * self.h);
        let (x0, rest) = iv.split_at(d);
        let (x1, rest) = rest.split_at(d);
        let (d0, d1) = rest.split_at(d);
        for i in 0..d {
            out[i] = b0 * x0[i] + b1 * d0[i] + b2 * x1[i] + b3 * d1[i];
        }
    }
}

/// Disjoint views of [`DdeSolver`]'s `buf`.
struct Work<'a> {
    x: &'a mut [f64],
    tmp: &'a mut [f64],
    k1: &'a mut [f64],
    k2: &'a mut [f64],
    k3: &'a mut [f64],
    k4: &'a mut [f64],
    xd0: &'a mut [f64],
    xd_mid: &'a mut [f64],
    xd1: &'a mut [f64],
    hist_dx: &'a mut [f64],
}

#[inline(always)]
fn split_work(buf: &mut [f64], d: usize) -> Work<'_> {
    let (x, r) = buf.split_at_mut(d);
    let (tmp, r) = r.split_at_mut(d);
    let (k1, r) = r.split_at_mut(d);
    let (k2, r) = r.split_at_mut(d);
    let (k3, r) = r.split_at_mut(d);
    let (k4, r) = r.split_at_mut(d);
    let (xd0, r) = r.split_at_mut(d);
    let (xd_mid, r) = r.split_at_mut(d);
    let (xd1, r) = r.split_at_mut(d);
    let hist_dx = &mut r[..d];
    Work { x, tmp, k1, k2, k3, k4, xd0, xd_mid, xd1, hist_dx }
}

/// Number of `dim`-long vectors in [`DdeSolver`]'s `buf`.
const WORK_VECTORS: usize = 10;

impl DdeSolver<ConstantHistory> {
    /// Solver with the constant history `x(t) = x0` for `t <= 0`.
    pub fn with_constant_history(x0: &[f64], step: f64, tau: f64, method: Method) -> Result<Self, DdeError> {
        Self::new(x0.len(), step, tau, method, ConstantHistory::new(x0.to_vec()))
    }
}

impl<H: InitialHistory> DdeSolver<H> {
    /// Builds a solver of dimension `dim` with step `h = step`, delay `tau`
    /// and initial history `history`; the state at `t = 0` is
    /// `history.eval(0)`.
    ///
    /// Errors: `dim == 0`, non-finite or non-positive step, negative or
    /// non-finite delay, `0 < τ < h` ([`DdeError::DelayShorterThanStep`]), a
    /// history of another dimension, or a history buffer too large.
    pub fn new(dim: usize, step: f64, tau: f64, method: Method, history: H) -> Result<Self, DdeError> {
        if dim == 0 {
            return Err(DdeError::ZeroDimension);
        }
        if let Some(hd) = history.dim() {
            if hd != dim {
                return Err(DdeError::HistoryDimension { dim, history: hd });
            }
        }
        if !(step.is_finite() && step > 0.0) {
            return Err(DdeError::InvalidStep { step });
        }
        if !(tau.is_finite() && tau >= 0.0) {
            return Err(DdeError::InvalidDelay { tau });
        }
        let r = delay_in_steps(tau, step);
        if tau > 0.0 && r < 1.0 {
            return Err(DdeError::DelayShorterThanStep { tau, step });
        }
        let cap = if tau == 0.0 {
            0
        } else {
            let intervals = r.ceil() + 2.0;
            let values = history_values(tau, step, dim);
            if values.is_nan() || values > MAX_HISTORY_VALUES as f64 {
                return Err(DdeError::HistoryTooLarge { tau, step, intervals });
            }
            intervals as usize
        };
        let mut buf = vec![0.0; WORK_VECTORS * dim];
        {
            let w = split_work(&mut buf, dim);
            history.eval(0.0, w.x, w.hist_dx);
        }
        Ok(Self {
            dim,
            h: step,
            tau,
            r,
            method,
            history,
            n: 0,
            n0: 0,
            buf,
            ring: vec![0.0; cap * 4 * dim],
            cap,
            write_slot: 0,
            xd0_ready: false,
            prepared: false,
            end_shared: false,
        })
    }

    /// State dimension.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Step size `h`.
    pub fn step_size(&self) -> f64 {
        self.h
    }

    /// The delay `τ` as given.
    pub fn delay(&self) -> f64 {
        self.tau
    }

    /// The delay in steps, `τ/h`, as used (snapped to an integer when it is
    /// one up to a relative 1e-9).
    pub fn delay_steps(&self) -> f64 {
        self.r
    }

    /// The one-step method.
    pub fn method(&self) -> Method {
        self.method
    }

    /// Number of grid intervals the history ring holds, `ceil(τ/h) + 2`
    /// (0 when `τ = 0`: nothing is stored).
    pub fn history_capacity(&self) -> usize {
        self.cap
    }

    /// Step index `n` of the current state.
    pub fn step_index(&self) -> u64 {
        self.n
    }

    /// Current time `t_n = (n0 + n) · h`.
    pub fn time(&self) -> f64 {
        (self.n0 + self.n) as f64 * self.h
    }

    /// The same solver started `n0` grid steps into the run (an agent that
    /// joins at t = n0 · h): its right-hand side sees that time, its
    /// history is the initial one up to its start. Time only: the delayed
    /// values and [`DdeSolver::interpolate`] count from its own start.
    pub fn starting_at(mut self, n0: u64) -> Self {
        self.n0 = n0;
        self
    }

    /// Current state `x(t_n)`.
    #[inline]
    pub fn state(&self) -> &[f64] {
        &self.buf[..self.dim]
    }

    /// The initial history.
    pub fn history(&self) -> &H {
        &self.history
    }

    /// Reads the delayed values `x(t − τ)` the next [`DdeSolver::step`] needs
    /// (they depend only on the stored history, not on its right-hand side).
    /// Optional: `step` does it when it was not done. Calling it for many
    /// solvers first and then stepping them lets the processor overlap the
    /// cache misses of their history reads. Idempotent until the next step.
    #[inline]
    pub fn prepare_delayed(&mut self) {
        match self.dim {
            2 => self.prepare_d::<2>(),
            4 => self.prepare_d::<4>(),
            6 => self.prepare_d::<6>(),
            _ => self.prepare_d::<0>(),
        }
    }

    #[inline(always)]
    fn prepare_d<const D: usize>(&mut self) {
        if self.prepared || self.tau == 0.0 {
            return;
        }
        let d = if D == 0 { self.dim } else { D };
        let view = HistoryView {
            dim: d,
            h: self.h,
            n: self.n,
            ring: &self.ring,
            cap: self.cap,
            write_slot: self.write_slot,
            history: &self.history,
        };
        let w = split_work(&mut self.buf, d);
        let nf = self.n as f64;
        if !self.xd0_ready {
            view.value_at_grid::<D>(nf - self.r, w.xd0, w.hist_dx);
        }
        if self.method == Method::Rk4 {
            view.value_at_grid::<D>(nf + 0.5 - self.r, w.xd_mid, w.hist_dx);
        }
        view.value_at_grid::<D>(nf + 1.0 - self.r, w.xd1, w.hist_dx);
        self.prepared = true;
    }

    /// Advances one step from `t_n` to `t_{n+1}` with the right-hand side
    /// `rhs(t, x, x_delayed, dx_out)`, held for the whole step.
    ///
    /// Delayed values `x(t − τ)` at the stage times come from the initial
    /// history (when `t − τ <= 0`) or from the Hermite interpolant of the
    /// stored intervals; with `τ = 0` the stage value itself is passed.
    ///
    /// Cost: RK4 calls `rhs` 4 times, Euler once; when `τ > 0` both call it
    /// once more at `(t_{n+1}, x_{n+1})` for the left derivative at the end
    /// of the interval, which the history needs for exact interpolation
    /// across input switches. No allocation.
    #[inline]
    pub fn step<F>(&mut self, rhs: &mut F)
    where
        F: FnMut(f64, &[f64], &[f64], &mut [f64]),
    {
        let mut fresh = Fresh(rhs);
        self.end_shared = false;
        match self.dim {
            2 => self.step_d::<2, _>(&mut fresh, false),
            4 => self.step_d::<4, _>(&mut fresh, false),
            6 => self.step_d::<6, _>(&mut fresh, false),
            _ => self.step_d::<0, _>(&mut fresh, false),
        }
    }

    /// [`DdeSolver::step`] with a right-hand side that is told, at each of
    /// its evaluations, which arguments it shares with the one before
    /// ([`Unchanged`]): stages 2 and 3 of RK4 share `t` and `x(t − τ)`, stage
    /// 4 and the end-of-step derivative too, and (when `τ > 0`) the first
    /// stage of this step shares all three with the end-of-step derivative
    /// of the previous `step_staged` call. The right-hand side may differ
    /// from step to step only in what `unchanged` does not cover (a held
    /// input); the states are the same bits as with [`DdeSolver::step`] when
    /// it returns the same bits.
    #[inline]
    pub fn step_staged<R: StagedRhs>(&mut self, rhs: &mut R) {
        let shared = self.end_shared;
        match self.dim {
            2 => self.step_d::<2, R>(rhs, shared),
            4 => self.step_d::<4, R>(rhs, shared),
            6 => self.step_d::<6, R>(rhs, shared),
            _ => self.step_d::<0, R>(rhs, shared),
        }
        // The end-of-step derivative is evaluated only with a history.
        self.end_shared = self.tau > 0.0;
    }

    /// [`DdeSolver::step`] with the dimension `D` known at compile time
    /// (`D = 0`: use `self.dim`); `first_shared`: the first stage's
    /// arguments are those of the last evaluation.
    #[inline(always)]
    fn step_d<const D: usize, R: StagedRhs>(&mut self, rhs: &mut R, first_shared: bool) {
        // What each evaluation shares with the one before (see `Unchanged`).
        const KEEP_T_XD: Unchanged = Unchanged { t: true, x: false, delayed: true };
        const KEEP_T: Unchanged = Unchanged { t: true, x: false, delayed: false };
        let first = if first_shared { Unchanged::ALL } else { Unchanged::NONE };
        self.prepare_d::<D>();
        let d = if D == 0 { self.dim } else { D };
        let n = self.n;
        let h = self.h;
        // Time runs from the solver's start; the history's grid from its own n.
        let nf = (self.n0 + n) as f64;
        let t0 = nf * h;
        let t1 = (nf + 1.0) * h;
        let delayed = self.tau > 0.0;
        let w = split_work(&mut self.buf, d);

        match self.method {
            Method::Rk4 => {
                let tm = (nf + 0.5) * h;
                let hh = 0.5 * h;
                // Without a delay the delayed argument is the stage value, so
                // it changes with x.
                let same_t = if delayed { KEEP_T_XD } else { KEEP_T };
                rhs.eval(t0, &*w.x, if delayed { &*w.xd0 } else { &*w.x }, first, w.k1);
                for i in 0..d {
                    w.tmp[i] = w.x[i] + hh * w.k1[i];
                }
                rhs.eval(tm, &*w.tmp, if delayed { &*w.xd_mid } else { &*w.tmp }, Unchanged::NONE, w.k2);
                for i in 0..d {
                    w.tmp[i] = w.x[i] + hh * w.k2[i];
                }
                rhs.eval(tm, &*w.tmp, if delayed { &*w.xd_mid } else { &*w.tmp }, same_t, w.k3);
                for i in 0..d {
                    w.tmp[i] = w.x[i] + h * w.k3[i];
                }
                rhs.eval(t1, &*w.tmp, if delayed { &*w.xd1 } else { &*w.tmp }, Unchanged::NONE, w.k4);
                let h6 = h / 6.0;
                for i in 0..d {
                    w.tmp[i] = w.x[i] + h6 * (w.k1[i] + 2.0 * (w.k2[i] + w.k3[i]) + w.k4[i]);
                }
            }
            Method::Euler => {
                rhs.eval(t0, &*w.x, if delayed { &*w.xd0 } else { &*w.x }, first, w.k1);
                for i in 0..d {
                    w.tmp[i] = w.x[i] + h * w.k1[i];
                }
            }
        }

        if delayed {
            // Left derivative at t_{n+1} with the same held right-hand side.
            // RK4's last stage was at (t1, ·, xd1) too; Euler's at t0.
            let end = if self.method == Method::Rk4 { KEEP_T_XD } else { Unchanged::NONE };
            rhs.eval(t1, &*w.tmp, &*w.xd1, end, w.k2);
            let base = self.write_slot * 4 * d;
            let iv = &mut self.ring[base..base + 4 * d];
            iv[..d].copy_from_slice(w.x);
            iv[d..2 * d].copy_from_slice(w.tmp);
            iv[2 * d..3 * d].copy_from_slice(w.k1);
            iv[3 * d..4 * d].copy_from_slice(w.k2);
            self.write_slot += 1;
            if self.write_slot == self.cap {
                self.write_slot = 0;
            }
            // x(t_{n+1} − τ) is the first delayed value of the next step.
            w.xd0.copy_from_slice(w.xd1);
            self.xd0_ready = true;
            self.prepared = false;
        }
        w.x.copy_from_slice(w.tmp);
        self.n = n + 1;
    }

    /// Dense output: writes `x(t)` and `x'(t)` for `t <= 0` (from the
    /// initial history) or for `t` in the stored window `[t_{n−cap}, t_n]`
    /// (Hermite interpolant; at a grid point the derivative is the right
    /// derivative, at `t_n` the left one). With `τ = 0` nothing is stored, so
    /// only `t <= 0` is available.
    pub fn interpolate(&self, t: f64, x: &mut [f64], dx: &mut [f64]) -> Result<(), DdeError> {
        let d = self.dim;
        for len in [x.len(), dx.len()] {
            if len != d {
                return Err(DdeError::BufferLength { expected: d, got: len });
            }
        }
        if t <= 0.0 {
            self.history.eval(t, x, dx);
            return Ok(());
        }
        let newest = self.n as f64 * self.h;
        let stored = self.n.min(self.cap as u64);
        let oldest_idx = self.n - stored;
        let oldest = oldest_idx as f64 * self.h;
        let out_of_range = DdeError::OutOfHistory { t, oldest, newest };
        if !t.is_finite() || stored == 0 {
            return Err(out_of_range);
        }
        let s = t / self.h;
        if s < oldest_idx as f64 || s > self.n as f64 {
            return Err(out_of_range);
        }
        let mut j = s.floor() as u64;
        if j >= self.n {
            j = self.n - 1;
        }
        let theta = s - j as f64;
        let view = HistoryView {
            dim: d,
            h: self.h,
            n: self.n,
            ring: &self.ring,
            cap: self.cap,
            write_slot: self.write_slot,
            history: &self.history,
        };
        let iv = view.interval(j, d);
        let b = hermite_basis(theta);
        let db = hermite_basis_deriv(theta);
        let (x0, rest) = iv.split_at(d);
        let (x1, rest) = rest.split_at(d);
        let (d0, d1) = rest.split_at(d);
        let h = self.h;
        for i in 0..d {
            x[i] = b[0] * x0[i] + b[1] * h * d0[i] + b[2] * x1[i] + b[3] * h * d1[i];
            dx[i] = (db[0] * x0[i] + db[2] * x1[i]) / h + db[1] * d0[i] + db[3] * d1[i];
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_2;

    /// `x(t) = sin t`, `x'(t) = cos t` (scalar), the exact solution of
    /// `y' = −y(t − π/2)`.
    #[derive(Debug)]
    struct SinHistory;

    impl InitialHistory for SinHistory {
        fn eval(&self, t: f64, x: &mut [f64], dx: &mut [f64]) {
            x[0] = t.sin();
            dx[0] = t.cos();
        }
    }

    fn integrate_to<H: InitialHistory>(
        solver: &mut DdeSolver<H>,
        t_end: f64,
        rhs: &mut impl FnMut(f64, &[f64], &[f64], &mut [f64]),
    ) {
        let steps = (t_end / solver.step_size()).round() as u64;
        while solver.step_index() < steps {
            solver.step(rhs);
        }
    }

    /// Exact solution of y' = −y(t − 1), y = 1 on t <= 0, by the method of
    /// steps: on [k−1, k] y is a polynomial of degree k; the coefficients
    /// are built by integrating the previous piece.
    fn method_of_steps_exact(t: f64) -> f64 {
        // pieces[k] = coefficients (in powers of t) of y on [k − 1, k].
        let mut pieces: Vec<Vec<f64>> = vec![vec![1.0]]; // history piece on [-1, 0]
        let k_max = t.ceil() as usize;
        let eval = |c: &[f64], x: f64| c.iter().rev().fold(0.0, |acc, a| acc * x + a);
        for k in 0..k_max {
            // y on [k, k+1]: y(t) = y(k) − ∫_k^t q(s − 1) ds, q = previous piece.
            let q = &pieces[k];
            // q(s − 1) as a polynomial in s: expand by binomials.
            let mut shifted = vec![0.0; q.len()];
            for (m, &a) in q.iter().enumerate() {
                // a (s − 1)^m
                let mut binom = 1.0;
                for (l, coef) in shifted.iter_mut().enumerate().take(m + 1) {
                    // coefficient of s^l in (s − 1)^m: C(m,l) (−1)^(m−l)
                    let sign = if (m - l) % 2 == 0 { 1.0 } else { -1.0 };
                    *coef += a * binom * sign;
                    binom = binom * (m - l) as f64 / (l + 1) as f64;
                }
            }
            let mut next = vec![0.0; q.len() + 1];
            for (l, &a) in shifted.iter().enumerate() {
                next[l + 1] = -a / (l + 1) as f64;
            }
            let y_k = eval(&pieces[k], k as f64);
            let at_k = eval(&next, k as f64);
            next[0] = y_k - at_k;
            pieces.push(next);
        }
        let k = (t.ceil() as usize).max(1);
        eval(&pieces[k], t)
    }

    #[test]
    fn method_of_steps_reference_matches_hand_derivation() {
        // y = 1 − t on [0, 1]; y = t²/2 − 2t + 3/2 on [1, 2].
        assert!((method_of_steps_exact(0.5) - 0.5).abs() < 1e-15);
        let t = 1.7;
        assert!((method_of_steps_exact(t) - (t * t / 2.0 - 2.0 * t + 1.5)).abs() < 1e-14);
        let expected = [(2.0, -0.5), (3.0, -1.0 / 6.0), (4.0, 5.0 / 24.0), (5.0, 19.0 / 120.0)];
        for (t, y) in expected {
            assert!((method_of_steps_exact(t) - y).abs() < 1e-14, "t = {t}");
        }
    }

    #[test]
    fn dde_unit_delay_matches_method_of_steps() {
        let mut solver = DdeSolver::with_constant_history(&[1.0], 0.01, 1.0, Method::Rk4).unwrap();
        assert_eq!(solver.delay_steps(), 100.0);
        assert_eq!(solver.history_capacity(), 102);
        let mut rhs = |_t: f64, _x: &[f64], xd: &[f64], dx: &mut [f64]| dx[0] = -xd[0];
        let expected = [(2.0, -0.5), (3.0, -1.0 / 6.0), (4.0, 5.0 / 24.0), (5.0, 19.0 / 120.0)];
        for (t, y) in expected {
            integrate_to(&mut solver, t, &mut rhs);
            assert_eq!(solver.step_index(), (t * 100.0) as u64);
            let err = (solver.state()[0] - y).abs();
            assert!(err <= 1e-9, "y({t}) = {} expected {y}, err {err:e}", solver.state()[0]);
        }
        // Dense output inside the window also matches the exact solution.
        let (mut x, mut dx) = ([0.0], [0.0]);
        for t in [4.005, 4.5, 4.999, 5.0] {
            solver.interpolate(t, &mut x, &mut dx).unwrap();
            assert!((x[0] - method_of_steps_exact(t)).abs() <= 1e-9, "t = {t}");
        }
    }

    /// Error at (the grid time nearest) t = 10 of y' = −y(t − π/2), history
    /// and exact solution sin t.
    fn sin_problem_error(h: f64, method: Method) -> f64 {
        let mut s = DdeSolver::new(1, h, FRAC_PI_2, method, SinHistory).unwrap();
        let mut rhs = |_t: f64, _x: &[f64], xd: &[f64], dx: &mut [f64]| dx[0] = -xd[0];
        integrate_to(&mut s, 10.0, &mut rhs);
        assert!((s.time() - 10.0).abs() <= h / 2.0);
        (s.state()[0] - s.time().sin()).abs()
    }

    /// RK4 + cubic Hermite history is 4th order. Steps h = τ/79, τ/158,
    /// τ/316 (≈ 0.02, 0.01, 0.005) put `t − τ` on the grid at stages 1 and 4
    /// and at mid-interval at stages 2, 3, so the interpolation error constant
    /// is the same for every h and the error ratios are the clean 2⁴.
    #[test]
    fn dde_rk4_is_fourth_order_with_interpolated_delay() {
        let errs: Vec<f64> =
            [79.0, 158.0, 316.0].iter().map(|&m| sin_problem_error(FRAC_PI_2 / m, Method::Rk4)).collect();
        for w in errs.windows(2) {
            let ratio = w[0] / w[1];
            assert!((12.0..=20.0).contains(&ratio), "errors {errs:?}, ratio {ratio}");
        }
        assert!(errs[2] < 1e-11, "errors {errs:?}");
    }

    /// With h = 0.02, 0.01, 0.005 exactly, `τ/h` = 78.54, 157.08, 314.16 is
    /// off the grid and the fractional position θ of `t − τ` in its interval
    /// changes with h. The cubic Hermite error ∝ θ²(1 − θ)² h⁴ then dominates
    /// RK4's own truncation error for this problem (about 10× at h = 0.02) and
    /// its constant changes with θ, so successive ratios are not 16 (measured
    /// ≈ 6.1 and 16.9); the error is still O(h⁴): bounded by C h⁴ with one C,
    /// and the least-squares slope of log error vs log h over h = 0.04 ..
    /// 0.0025 is 4.
    #[test]
    fn dde_rk4_off_grid_delay_error_is_o_h4() {
        let hs = [0.04, 0.02, 0.01, 0.005, 0.0025];
        let errs: Vec<f64> = hs.iter().map(|&h| sin_problem_error(h, Method::Rk4)).collect();
        let scaled: Vec<f64> = errs.iter().zip(&hs).map(|(e, h)| e / h.powi(4)).collect();
        let (lo, hi) = scaled.iter().fold((f64::INFINITY, 0.0_f64), |(lo, hi), &c| (lo.min(c), hi.max(c)));
        assert!(hi < 0.02 && hi / lo < 5.0, "errors {errs:?}, e/h^4 {scaled:?}");
        let (lx, ly): (Vec<f64>, Vec<f64>) = hs.iter().zip(&errs).map(|(h, e)| (h.ln(), e.ln())).unzip();
        let n = lx.len() as f64;
        let (mx, my) = (lx.iter().sum::<f64>() / n, ly.iter().sum::<f64>() / n);
        let sxy: f64 = lx.iter().zip(&ly).map(|(x, y)| (x - mx) * (y - my)).sum();
        let sxx: f64 = lx.iter().map(|x| (x - mx) * (x - mx)).sum();
        let slope = sxy / sxx;
        assert!((3.7..=4.4).contains(&slope), "slope {slope}, errors {errs:?}");
    }

    #[test]
    fn dde_euler_is_first_order() {
        let errs: Vec<f64> = [0.02, 0.01, 0.005].iter().map(|&h| sin_problem_error(h, Method::Euler)).collect();
        for w in errs.windows(2) {
            let ratio = w[0] / w[1];
            assert!((1.7..=2.3).contains(&ratio), "errors {errs:?}, ratio {ratio}");
        }
    }

    /// y' = u_n (held input switching every step), z' = y(t − τ), τ = 3h:
    /// y is piecewise linear with kinks at grid points, so the Hermite history
    /// is exact only if it keeps the one-sided derivatives of each interval.
    #[test]
    fn dde_history_is_exact_across_held_input_switches() {
        let h = 0.1;
        let m = 3u64;
        let tau = m as f64 * h;
        let u = |n: u64| ((n as f64) * 1.3).sin() + 0.5;
        let y0 = 0.25;
        let mut s = DdeSolver::with_constant_history(&[y0, 0.0], h, tau, Method::Rk4).unwrap();
        let steps = 40u64;
        // Exact grid values of y.
        let mut y = vec![y0];
        for n in 0..steps {
            y.push(y[n as usize] + h * u(n));
        }
        let y_at = |k: i64| if k <= 0 { y0 } else { y[k as usize] };
        let mut z = 0.0;
        for n in 0..steps {
            let un = u(n);
            let mut rhs = |_t: f64, _x: &[f64], xd: &[f64], dx: &mut [f64]| {
                dx[0] = un;
                dx[1] = xd[0];
            };
            s.step(&mut rhs);
            // ∫ over [t_n, t_{n+1}] of the linear piece y(· − τ).
            let k = n as i64 - m as i64;
            z += h * 0.5 * (y_at(k) + y_at(k + 1));
            assert!((s.state()[0] - y[n as usize + 1]).abs() < 1e-13);
            assert!((s.state()[1] - z).abs() < 1e-13, "step {n}");
        }
        // Dense output reproduces the piecewise linear y, including its
        // one-sided slopes.
        let (mut x, mut dx) = ([0.0; 2], [0.0; 2]);
        for n in (steps - 4)..steps {
            for theta in [0.0, 0.3, 0.5, 0.9] {
                let t = (n as f64 + theta) * h;
                s.interpolate(t, &mut x, &mut dx).unwrap();
                let exact = y[n as usize] + theta * h * u(n);
                assert!((x[0] - exact).abs() < 1e-13);
                assert!((dx[0] - u(n)).abs() < 1e-11);
            }
        }
    }

    #[test]
    fn dde_zero_delay_reads_current_stage_value() {
        // y' = −y(t − 0) = −y: plain ODE, exact e^{−t}.
        let mut s = DdeSolver::with_constant_history(&[1.0], 0.01, 0.0, Method::Rk4).unwrap();
        assert_eq!(s.history_capacity(), 0);
        let mut rhs = |_t: f64, x: &[f64], xd: &[f64], dx: &mut [f64]| {
            assert_eq!(x, xd);
            dx[0] = -xd[0];
        };
        integrate_to(&mut s, 1.0, &mut rhs);
        assert!((s.state()[0] - (-1f64).exp()).abs() < 1e-10);
        assert!((s.time() - 1.0).abs() < 1e-15);
    }

    #[test]
    fn dde_delay_equal_to_step_is_supported() {
        // y' = −y(t − h) with τ = h: delayed values are grid values.
        let h = 0.01;
        let mut s = DdeSolver::with_constant_history(&[1.0], h, h, Method::Rk4).unwrap();
        let mut seen = Vec::new();
        let mut rhs = |t: f64, _x: &[f64], xd: &[f64], dx: &mut [f64]| {
            seen.push((t, xd[0]));
            dx[0] = -xd[0];
        };
        s.step(&mut rhs);
        s.step(&mut rhs);
        let x1 = {
            let (mut x, mut dx) = ([0.0], [0.0]);
            s.interpolate(h, &mut x, &mut dx).unwrap();
            x[0]
        };
        // On step 1 the stage at t_1 reads x(0) = 1, the last one x(t_1).
        let step1: Vec<_> = seen.iter().filter(|(t, _)| *t >= h * 0.999).collect();
        assert_eq!(step1[0].1, 1.0);
        assert_eq!(step1.last().unwrap().1, x1);
        assert!((x1 - (1.0 - h)).abs() < 1e-15);
    }

    #[test]
    fn dde_times_come_from_the_step_index() {
        let h = 0.1;
        let mut s = DdeSolver::with_constant_history(&[0.0], h, 0.3, Method::Euler).unwrap();
        let mut last_t = 0.0;
        let mut rhs = |t: f64, _x: &[f64], _xd: &[f64], dx: &mut [f64]| {
            last_t = t;
            dx[0] = 1.0;
        };
        for _ in 0..1000 {
            s.step(&mut rhs);
        }
        assert_eq!(s.time(), 1000.0 * h);
        assert_eq!(last_t, 1000.0 * h);
    }

    #[test]
    fn dde_history_ring_is_bounded_and_old_times_are_rejected() {
        let h = 0.01;
        let mut s = DdeSolver::with_constant_history(&[1.0], h, 0.05, Method::Rk4).unwrap();
        assert_eq!(s.history_capacity(), 7);
        let mut rhs = |_t: f64, _x: &[f64], xd: &[f64], dx: &mut [f64]| dx[0] = -xd[0];
        for _ in 0..100 {
            s.step(&mut rhs);
        }
        let (mut x, mut dx) = ([0.0], [0.0]);
        assert!(s.interpolate(0.94, &mut x, &mut dx).is_ok());
        assert!(s.interpolate(1.0, &mut x, &mut dx).is_ok());
        assert!(matches!(s.interpolate(0.92, &mut x, &mut dx), Err(DdeError::OutOfHistory { .. })));
        assert!(matches!(s.interpolate(1.01, &mut x, &mut dx), Err(DdeError::OutOfHistory { .. })));
        assert!(s.interpolate(-3.0, &mut x, &mut dx).is_ok());
        assert_eq!((x[0], dx[0]), (1.0, 0.0));
        let mut long = [0.0; 2];
        assert!(matches!(s.interpolate(0.95, &mut long, &mut dx), Err(DdeError::BufferLength { expected: 1, got: 2 })));
    }

    #[test]
    fn dde_rejects_bad_parameters() {
        let c = |x: &[f64], h, tau| DdeSolver::with_constant_history(x, h, tau, Method::Rk4);
        assert!(matches!(c(&[], 0.1, 0.0), Err(DdeError::ZeroDimension)));
        assert!(matches!(c(&[1.0], 0.0, 0.0), Err(DdeError::InvalidStep { .. })));
        assert!(matches!(c(&[1.0], f64::NAN, 0.0), Err(DdeError::InvalidStep { .. })));
        assert!(matches!(c(&[1.0], 0.1, -1.0), Err(DdeError::InvalidDelay { .. })));
        assert!(matches!(c(&[1.0], 0.1, f64::INFINITY), Err(DdeError::InvalidDelay { .. })));
        assert!(matches!(c(&[1.0], 0.1, 0.05), Err(DdeError::DelayShorterThanStep { .. })));
        assert!(matches!(c(&[1.0], 1e-12, 1e6), Err(DdeError::HistoryTooLarge { .. })));
        // τ = h up to rounding is accepted.
        assert!(c(&[1.0], 0.1, 0.3 - 0.2).is_ok());
        let r = DdeSolver::new(2, 0.1, 0.0, Method::Rk4, ConstantHistory::new(vec![1.0]));
        assert!(matches!(r, Err(DdeError::HistoryDimension { dim: 2, history: 1 })));
    }

    #[test]
    fn dde_delay_steps_snap_to_grid() {
        let s = DdeSolver::with_constant_history(&[1.0], 0.001, 0.13, Method::Rk4).unwrap();
        assert_eq!(s.delay_steps(), 130.0);
        assert_eq!(s.history_capacity(), 132);
        let s = DdeSolver::with_constant_history(&[1.0], 0.0012, 0.13, Method::Rk4).unwrap();
        assert!((s.delay_steps() - 0.13 / 0.0012).abs() < 1e-12);
        assert_eq!(s.history_capacity(), 111);
    }

    /// A staged right-hand side `y' = −y(t − τ) + u(t) + sin(x)` that
    /// checks every `Unchanged` flag it is given against the arguments of
    /// its own previous call, bit for bit, and counts what it was told.
    struct Checked {
        prev: Option<(f64, Vec<f64>, Vec<f64>)>,
        u: f64,
        kept: [usize; 3],
        all: usize,
    }

    impl StagedRhs for Checked {
        fn eval(&mut self, t: f64, x: &[f64], xd: &[f64], un: Unchanged, dx: &mut [f64]) {
            if let Some((pt, px, pxd)) = &self.prev {
                let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                assert!(!un.t || pt.to_bits() == t.to_bits(), "t said unchanged: {pt} vs {t}");
                assert!(!un.x || bits(px) == bits(x), "x said unchanged");
                assert!(!un.delayed || bits(pxd) == bits(xd), "x(t − τ) said unchanged");
            } else {
                assert_eq!(un, Unchanged::NONE, "nothing to share with");
            }
            self.kept[0] += usize::from(un.t);
            self.kept[1] += usize::from(un.x);
            self.kept[2] += usize::from(un.delayed);
            self.all += usize::from(un == Unchanged::ALL);
            self.prev = Some((t, x.to_vec(), xd.to_vec()));
            for i in 0..x.len() {
                dx[i] = -xd[i] + self.u + (x[i] * (i + 1) as f64).sin();
            }
        }
    }

    #[test]
    fn dde_staged_flags_are_true_and_the_states_are_those_of_step() {
        for method in [Method::Rk4, Method::Euler] {
            for tau in [0.0, 0.03, 0.0537] {
                let h = 0.01;
                let mut staged = DdeSolver::with_constant_history(&[0.4, -0.1], h, tau, method).unwrap();
                let mut plain = staged.clone();
                let mut rhs = Checked { prev: None, u: 0.0, kept: [0; 3], all: 0 };
                for n in 0..200u64 {
                    let u = (n as f64 * 0.7).sin();
                    rhs.u = u;
                    if n == 120 {
                        // A plain step in between: the next staged one may share nothing.
                        let mut f = |_t: f64, x: &[f64], xd: &[f64], dx: &mut [f64]| {
                            for i in 0..x.len() {
                                dx[i] = -xd[i] + u + (x[i] * (i + 1) as f64).sin();
                            }
                        };
                        staged.step(&mut f);
                        rhs.prev = None;
                    } else {
                        staged.step_staged(&mut rhs);
                    }
                    let mut f = |_t: f64, x: &[f64], xd: &[f64], dx: &mut [f64]| {
                        for i in 0..x.len() {
                            dx[i] = -xd[i] + u + (x[i] * (i + 1) as f64).sin();
                        }
                    };
                    plain.step(&mut f);
                    let bits = |s: &DdeSolver| s.state().iter().map(|x| x.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(&staged), bits(&plain), "{method:?} τ = {tau} step {n}");
                }
                // What is shared, per step: RK4 with a delay: t twice (stages
                // 2→3, 4→end), the delayed value twice, and all of the first
                // stage; without a delay only t (stages 2→3); Euler with a
                // delay only the first stage.
                let steps = 199;
                let (t, x, xd, all) = match (method, tau > 0.0) {
                    (Method::Rk4, true) => (3, 1, 3, 1),
                    (Method::Rk4, false) => (1, 0, 0, 0),
                    (Method::Euler, true) => (1, 1, 1, 1),
                    (Method::Euler, false) => (0, 0, 0, 0),
                };
                // Step 0 and the step after the plain one have no first share.
                let shared_first = if tau > 0.0 { steps - 2 } else { 0 };
                assert_eq!(rhs.all, all * shared_first, "{method:?} τ = {tau}");
                let first = if all > 0 { shared_first } else { 0 };
                assert_eq!(rhs.kept[1], x * first, "{method:?} τ = {tau}");
                assert_eq!(rhs.kept[0], (t - all) * steps + first, "{method:?} τ = {tau}");
                assert_eq!(rhs.kept[2], (xd - all) * steps + first, "{method:?} τ = {tau}");
            }
        }
    }

    #[test]
    fn method_serde_names_are_lowercase() {
        #[derive(Debug, Deserialize, Serialize, PartialEq)]
        struct W {
            m: Method,
        }
        let w: W = toml::from_str("m = \"euler\"").unwrap();
        assert_eq!(w.m, Method::Euler);
        let w: W = toml::from_str("m = \"rk4\"").unwrap();
        assert_eq!(w.m, Method::Rk4);
        assert!(toml::from_str::<W>("m = \"RK4\"").is_err());
        assert_eq!(toml::to_string(&W { m: Method::Rk4 }).unwrap().trim(), "m = \"rk4\"");
        assert_eq!(Method::default(), Method::Rk4);
    }

    /// A solver started n0 steps into the run (an agent that joins) sees
    /// the run's time, and its delayed values are its constant history
    /// until τ after its own start: x' = t + x(t − τ) from x = 1 at t = 2.
    #[test]
    fn a_solver_started_later_sees_the_run_time_and_its_own_history() {
        let h = 0.01;
        let mut late = DdeSolver::with_constant_history(&[1.0], h, 0.05, Method::Rk4).unwrap().starting_at(200);
        let mut times = Vec::new();
        for _ in 0..3 {
            late.step(&mut |t, _x: &[f64], xd: &[f64], dx: &mut [f64]| {
                times.push(t);
                assert_eq!(xd[0], 1.0, "the constant history for 5 steps");
                dx[0] = t + xd[0];
            });
        }
        assert_eq!(times[0], 2.0, "its first stage at t = 200 h");
        assert!((late.time() - 2.03).abs() < 1e-12, "{}", late.time());
        // x(2 + s) = 1 + 3 s + s^2 / 2 while the history is constant (RK4 exact on a quadratic).
        assert!((late.state()[0] - (1.0 + 0.09 + 0.00045)).abs() < 1e-12, "{}", late.state()[0]);
        assert_eq!(late.step_index(), 3);
    }
}
