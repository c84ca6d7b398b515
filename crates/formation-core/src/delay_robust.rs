//! The delay-robust variant of the local law (`[controller.robust]`;
//! docs/realtime.md, "A controller for communication delay").
//!
//! The paper compensates the *state* delay τ_i inside the plant with the
//! known bound Υ_i (eqs. 15_26, C); the delay of the *messages* (state to the
//! agent, control back to the plant) enters the loop itself, and a loop of
//! gain ω with a delay D keeps its phase margin only while ωD < π/2. This
//! module holds the two pieces the variant adds to eq. (15_26):
//!
//! - **gains bounded by the delay** ([`GainCaps`]): the loop gain of s_i
//!   (c_i of eq. C with the Υ² term of eq. 15_26) and the boundary-layer gain
//!   of sgn(s_i) are capped so that ω·D̂·κ ≤ π/2 for the measured loop delay
//!   D̂ and a safety factor κ: the margin is κ times the delay measured;
//! - **prediction over the measured age** ([`RobustDesign::Predict`], a Smith
//!   predictor with a disturbance observer): the agent's own state is carried
//!   forward from its sampling instant to the instant its control will act,
//!   with the controls it sent itself (through a nominal input gain ĝ) and an
//!   observed acceleration; neighbours and the target are extrapolated from
//!   their last state and rate. What the prediction gets wrong is only
//!   (g − ĝ)·u, so the cap applies to the residual gain ρ = (ḡ − g̲)/2
//!   instead of ḡ. The observed acceleration enters the prediction only:
//!   cancelling it in the control too was more accurate in the model, but
//!   fed the error of a control's real application instant (up to a tick)
//!   back into u on real processes (docs/realtime.md).
//!
//! Everything is a function of the message timestamps (`t`) and the time
//! `now` the driver gives: no clock is read here.

use crate::messages::{AgentState, LeaderBroadcast};
use serde::{Deserialize, Serialize};
use std::collections::VecDeque;

/// Time constant of the measured loop delay's return after a peak (s): a
/// late message raises the delay (and lowers the gains) at once; they come
/// back slowly, so that jitter and loss do not make the gains flicker.
const DELAY_HOLD: f64 = 1.0;

/// How far back an agent keeps the controls it sent (s): a prediction starts
/// at its own state's sampling instant, never this old in a run that holds.
const HISTORY: f64 = 2.0;

/// And at most this many of them, whatever the control period.
const MAX_SENT: usize = 8192;

/// Which design of the variant runs (`controller.robust.design`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum RobustDesign {
    /// Prediction over the measured ages, with the gains bounded by the
    /// delay for the residual (g − ĝ).
    #[default]
    Predict,
    /// The gains bounded by the delay alone (no prediction).
    Bound,
}

/// `[controller.robust]` as the agent runs it (validated in `scenario`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RobustSettings {
    /// The design.
    pub design: RobustDesign,
    /// κ ≥ 1: the designed margin is κ times the measured loop delay.
    pub safety: f64,
    /// Upper bound ḡ of g_i's eigenvalues (the paper's Assumption 1 gives
    /// only the lower one; Example 2 has g_i ∈ [0, 2]).
    pub g_upper: f64,
    /// Time constant of the disturbance observer (s), `Predict` only.
    pub observer: f64,
    /// The latency of the control on its way back to the plant (s); `None`:
    /// taken equal to the own state's measured age (symmetric links).
    pub control_latency: Option<f64>,
}

impl RobustDesign {
    /// The design's name as the scenario and `summary.json` spell it.
    pub fn name(self) -> &'static str {
        match self {
            RobustDesign::Predict => "predict",
            RobustDesign::Bound => "bound",
        }
    }
}

impl RobustSettings {
    /// The nominal input gain ĝ = (g̲ + ḡ)/2 of the prediction.
    pub fn nominal_gain(&self, g_lower: f64) -> f64 {
        0.5 * (g_lower + self.g_upper)
    }

    /// ρ: the part of the input gain that acts through the loop delay, which
    /// is all of it (ḡ) without prediction and |g − ĝ| ≤ (ḡ − g̲)/2 with it.
    pub fn residual_gain(&self, g_lower: f64) -> f64 {
        match self.design {
            RobustDesign::Bound => self.g_upper,
            RobustDesign::Predict => 0.5 * (self.g_upper - g_lower).max(0.0),
        }
    }

    /// The largest loop gain ω (s⁻¹) with margin κ·D for a loop delay `delay`
    /// (an integrator loop ω e^{−sD}/s keeps a phase margin while ωD < π/2).
    pub fn bandwidth(&self, delay: f64) -> f64 {
        std::f64::consts::FRAC_PI_2 / (self.safety * delay)
    }
}

/// The caps of one control step (see the module docs).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GainCaps {
    /// Largest c_i + Υ²/(2 g̲ ‖s‖²), the total gain on s_i.
    pub s_gain: f64,
    /// Smallest boundary layer of sgn(s_i).
    pub sign_eps: f64,
    /// Largest k_v (eq. 10, and its derivative in γ_i of eq. 15-1): the
    /// formation loop, of gain up to k_v |N_i|, must stay slower than the
    /// capped loop of s_i, of gain at least g̲ · `s_gain`.
    pub k_v: f64,
}

/// A control the agent sent, and when (the driver's `now`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SentControl {
    /// When it was sent (s, plant time as the agent knows it).
    pub t: f64,
    /// u_i.
    pub u: Vec<f64>,
}

/// What the variant carries from step to step (part of a checkpoint).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct RobustState {
    /// The controls sent, oldest first.
    pub sent: VecDeque<SentControl>,
    /// The previous own state (time, velocity) the observer differences against.
    pub own_prev: Option<(f64, Vec<f64>)>,
    /// The observed acceleration d̂ = v̇ − ĝ u (f, h, w and the (g − ĝ) u mismatch).
    pub disturbance: Vec<f64>,
    /// The previous broadcast, for the target's rates.
    pub broadcast_prev: Option<LeaderBroadcast>,
    /// Rates of ė_r and v_r from the last two broadcasts.
    pub broadcast_rates: Option<(Vec<f64>, Vec<f64>)>,
    /// The measured loop delay D̂ (peak-held, s) and when it was last updated.
    pub delay: Option<(f64, f64)>,
}

/// The variant's part of an agent controller.
#[derive(Debug, Clone)]
pub(crate) struct DelayRobust {
    pub(crate) settings: RobustSettings,
    pub(crate) state: RobustState,
    control_period: f64,
    g_lower: f64,
}

/// The inputs of one step as the law sees them, predicted to the instant the
/// control will act.
#[derive(Debug, Clone)]
pub(crate) struct Predicted {
    pub(crate) own: AgentState,
    pub(crate) neighbors: Vec<AgentState>,
    pub(crate) broadcast: LeaderBroadcast,
}

impl DelayRobust {
    pub(crate) fn new(settings: RobustSettings, control_period: f64, g_lower: f64, dim: usize) -> Self {
        let state = RobustState { disturbance: vec![0.0; dim], ..RobustState::default() };
        Self { settings, state, control_period, g_lower }
    }

    /// The first instant of the plant's grid at or after `t`: a control that
    /// arrives at t acts from there (the plant holds each control over a
    /// period; in real time it takes a control at its next tick).
    fn on_grid(&self, t: f64) -> f64 {
        let dt = self.control_period;
        (t / dt - 1e-9).ceil() * dt
    }

    /// The control the plant holds at plant time `tau`, when a control sent at
    /// t acts from the grid instant after t + `latency` (zero before the first).
    fn applied(&self, tau: f64, latency: f64) -> Option<&[f64]> {
        // A hair of slack, so that a control acting from an instant counts there.
        let cut = tau + 1e-9 * self.control_period;
        let i = self.state.sent.partition_point(|c| self.on_grid(c.t + latency) <= cut);
        i.checked_sub(1).map(|i| self.state.sent[i].u.as_slice())
    }

    /// ∫ of the applied control over [from, to) by Δ-long pieces (each piece's
    /// control sampled at its start), added into `acc` scaled by `scale`.
    fn integrate_applied(&self, from: f64, to: f64, latency: f64, scale: f64, acc: &mut [f64]) {
        let mut tau = from;
        while tau < to - 1e-12 {
            let h = (to - tau).min(self.control_period);
            if let Some(u) = self.applied(tau, latency) {
                acc.iter_mut().zip(u).for_each(|(a, u)| *a += scale * h * u);
            }
            tau += h;
        }
    }

    /// Step at `now` (the driver's plant time): updates the measured delay,
    /// the observer and the target's rates, and returns the caps and, for
    /// `Predict`, the inputs predicted to `now` + the control's latency.
    pub(crate) fn begin(
        &mut self,
        now: f64,
        own: &AgentState,
        neighbors: &[&AgentState],
        broadcast: &LeaderBroadcast,
        b: f64,
    ) -> (GainCaps, Option<Predicted>) {
        let degree = neighbors.len().max(1) as f64;
        let own_age = (now - own.t).max(0.0);
        let latency = self.settings.control_latency.unwrap_or(own_age);
        // The control computed now acts from `acts`; the loop delay runs from
        // the own state's sampling to the end of that period of hold.
        let acts = self.on_grid(now + latency).max(own.t);
        let measured = acts - own.t + self.control_period;
        let delay = match self.state.delay {
            // Back down by the share of a hold time since the last step: an
            // exponential return, time constant DELAY_HOLD.
            Some((held, at)) if measured < held && now - at < DELAY_HOLD => {
                held + (measured - held) * ((now - at) / DELAY_HOLD).max(0.0)
            }
            _ => measured,
        };
        self.state.delay = Some((delay, now));
        let omega = self.settings.bandwidth(delay);
        let rho = self.settings.residual_gain(self.g_lower);
        let caps = GainCaps {
            s_gain: if rho > 0.0 { omega / rho } else { f64::INFINITY },
            sign_eps: b * rho / (self.g_lower * omega),
            k_v: if rho > 0.0 { omega * self.g_lower / (rho * degree) } else { f64::INFINITY },
        };
        let predicted = match self.settings.design {
            RobustDesign::Bound => None,
            RobustDesign::Predict => Some(self.predict(acts, latency, omega, own, neighbors, broadcast)),
        };
        (caps, predicted)
    }

    fn predict(
        &mut self,
        end: f64,
        latency: f64,
        omega: f64,
        own: &AgentState,
        neighbors: &[&AgentState],
        broadcast: &LeaderBroadcast,
    ) -> Predicted {
        let d = own.p.len();
        let g_hat = self.settings.nominal_gain(self.g_lower);
        // Observer: d̂ ← d̂ + α (Δv/δ − ĝ ū − d̂) on every new own state. It
        // is a loop through the delay too: its rate is bounded by ω.
        let time_constant = self.settings.observer.max(1.0 / omega);
        if let Some((t_prev, v_prev)) = &self.state.own_prev {
            let delta = own.t - t_prev;
            if delta > 0.0 {
                let mut mean_u = vec![0.0; d];
                self.integrate_applied(*t_prev, own.t, latency, 1.0 / delta, &mut mean_u);
                let alpha = (delta / time_constant).min(1.0);
                for l in 0..d {
                    let raw = (own.v[l] - v_prev[l]) / delta - g_hat * mean_u[l];
                    self.state.disturbance[l] += alpha * (raw - self.state.disturbance[l]);
                }
            }
        }
        if self.state.own_prev.as_ref().is_none_or(|(t, _)| own.t > *t) {
            self.state.own_prev = Some((own.t, own.v.clone()));
        }
        // Own: from its sampling instant to `end`, with the controls the
        // plant holds meanwhile and the observed acceleration.
        let mut p = own.p.clone();
        let mut v = own.v.clone();
        let mut tau = own.t;
        let mut a = vec![0.0; d];
        while tau < end - 1e-12 {
            let h = (end - tau).min(self.control_period);
            let u = self.applied(tau, latency);
            for l in 0..d {
                a[l] = self.state.disturbance[l] + u.map_or(0.0, |u| g_hat * u[l]);
                p[l] += h * v[l] + 0.5 * h * h * a[l];
                v[l] += h * a[l];
            }
            tau += h;
        }
        let own_pred = AgentState { step: own.step, t: end, agent: own.agent, p, v };
        // Neighbours: constant velocity from their sampling instant.
        let neighbors = neighbors
            .iter()
            .map(|nb| {
                let h = end - nb.t;
                let p = nb.p.iter().zip(&nb.v).map(|(p, v)| p + h * v).collect();
                AgentState { step: own.step, t: end, agent: nb.agent, p, v: nb.v.clone() }
            })
            .collect();
        // Target: the rates of ė_r and v_r from the last two broadcasts.
        if let Some(prev) = &self.state.broadcast_prev {
            let delta = broadcast.t - prev.t;
            if delta > 0.0 {
                let rate = |new: &[f64], old: &[f64]| new.iter().zip(old).map(|(n, o)| (n - o) / delta).collect();
                self.state.broadcast_rates =
                    Some((rate(&broadcast.e_r_dot, &prev.e_r_dot), rate(&broadcast.v_r, &prev.v_r)));
            }
        }
        if self.state.broadcast_prev.as_ref().is_none_or(|b| broadcast.t > b.t) {
            self.state.broadcast_prev = Some(broadcast.clone());
        }
        let h = end - broadcast.t;
        let zeros = vec![0.0; d];
        let (e_ddot, v_dot) = self.state.broadcast_rates.as_ref().map_or((&zeros, &zeros), |(e, v)| (e, v));
        let bc = LeaderBroadcast {
            step: own.step,
            t: end,
            e_r: (0..d).map(|l| broadcast.e_r[l] + h * broadcast.e_r_dot[l] + 0.5 * h * h * e_ddot[l]).collect(),
            e_r_dot: (0..d).map(|l| broadcast.e_r_dot[l] + h * e_ddot[l]).collect(),
            v_r: (0..d).map(|l| broadcast.v_r[l] + h * v_dot[l]).collect(),
        };
        Predicted { own: own_pred, neighbors, broadcast: bc }
    }

    /// The control sent at `now`, kept for the prediction.
    pub(crate) fn sent(&mut self, now: f64, u: &[f64]) {
        let sent = &mut self.state.sent;
        // Kept in sending order: a real-time `now` (a state's time plus its
        // measured age) can come out a hair earlier than the last one.
        let t = sent.back().map_or(now, |c| c.t.max(now));
        sent.push_back(SentControl { t, u: u.to_vec() });
        while sent.len() > MAX_SENT || (sent.len() > 1 && sent[1].t <= now - HISTORY) {
            sent.pop_front();
        }
    }
}

/// What the linearised analysis predicts for a scenario's law (`formation
/// check`; docs/realtime.md): the loops closed through the messages, each an
/// integrator loop ω e^{−sD}/s with a phase margin while ωD < π/2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarginPrediction {
    /// ḡ the analysis assumed (the robust table's, else Example 2's bound 2).
    pub g_upper: f64,
    /// The fastest loop of the paper's law (s⁻¹): the larger of the loop of
    /// s_i, ḡ c_min with c_min of eq. (C) at ∫Υ² = 0, and the relative
    /// velocity loop through σ̇_i, ḡ k_v |N_i| / g̲.
    pub paper_gain: f64,
    /// The paper law's loop delay margin π/(2ω) (s).
    pub paper_loop_delay: f64,
    /// The same per link, two hops and one period of hold: (D − Δ)/2 (s).
    pub paper_link_latency: f64,
    /// With the variant: the loop delay up to which it keeps the paper's gains
    /// (above it they fall as 1/delay, holding the margin at κ × the delay).
    pub robust_full_gain_delay: Option<f64>,
    /// The same per link (s).
    pub robust_full_gain_link: Option<f64>,
}

/// The prediction for `gains` at control period `control_period`, on a graph
/// whose largest neighbourhood is `max_degree`.
pub fn predict_margin(
    gains: &crate::controller::ControlGains,
    control_period: f64,
    max_degree: usize,
) -> MarginPrediction {
    let g_upper = gains.robust.as_ref().map_or(2.0, |r| r.g_upper);
    let degree = max_degree.max(1) as f64;
    let c_min = gains.gamma / gains.g_lower * (1.0 + gains.k_c / (2.0 * gains.gamma));
    let paper_gain = (g_upper * c_min).max(g_upper * gains.k_v * degree / gains.g_lower);
    let paper_loop_delay = std::f64::consts::FRAC_PI_2 / paper_gain;
    let per_link = |d: f64| ((d - control_period) / 2.0).max(0.0);
    let full = gains.robust.as_ref().map(|r| {
        let rho = r.residual_gain(gains.g_lower);
        // The caps bind once ω(D)/ρ < c_min, or ω(D) g̲/(ρ|N_i|) < k_v.
        let need = (rho * c_min).max(rho * gains.k_v * degree / gains.g_lower);
        std::f64::consts::FRAC_PI_2 / (r.safety * need)
    });
    MarginPrediction {
        g_upper,
        paper_gain,
        paper_loop_delay,
        paper_link_latency: per_link(paper_loop_delay),
        robust_full_gain_delay: full,
        robust_full_gain_link: full.map(per_link),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn settings(control_latency: Option<f64>) -> RobustSettings {
        RobustSettings { design: RobustDesign::Predict, safety: 2.0, g_upper: 1.0, observer: 0.1, control_latency }
    }

    fn u_at(t: f64) -> Vec<f64> {
        vec![libm::sin(3.0 * t), libm::cos(2.0 * t)]
    }

    #[test]
    fn the_own_prediction_is_exact_for_a_known_input_gain_and_no_disturbance() {
        // ĝ = g = 1 (g̲ = ḡ = 1), a double integrator under zero-order hold:
        // the control sent at t acts on the plant from t + L.
        let (dt, latency) = (0.01, 0.03);
        let mut r = DelayRobust::new(settings(Some(latency)), dt, 1.0, 2);
        let (mut p, mut v) = (vec![0.5, -0.25], vec![0.1, 0.2]);
        let mut history = Vec::new();
        for k in 0..80u32 {
            let t = f64::from(k) * dt;
            history.push((t, p.clone(), v.clone()));
            r.sent(t, &u_at(t));
            // The plant over [t, t + dt) with the control sent at t − L.
            let sent = f64::from(k) - latency / dt;
            let a = if sent >= -1e-9 { u_at(sent.round() * dt) } else { vec![0.0, 0.0] };
            for l in 0..2 {
                p[l] += dt * v[l] + 0.5 * dt * dt * a[l];
                v[l] += dt * a[l];
            }
        }
        // At now = 0.75 the agent holds its state of t = 0.70 (age 50 ms) and
        // predicts to 0.78, where its control will act.
        let (t_own, p_own, v_own) = history[70].clone();
        let own = AgentState { step: 70, t: t_own, agent: 1, p: p_own, v: v_own };
        let b = LeaderBroadcast { step: 70, t: t_own, e_r: vec![0.0; 2], e_r_dot: vec![0.0; 2], v_r: vec![0.0; 2] };
        let predicted = r.predict(0.75 + latency, latency, 1.0, &own, &[], &b);
        let (_, p_true, v_true) = &history[78];
        for l in 0..2 {
            assert!((predicted.own.p[l] - p_true[l]).abs() < 1e-12, "{:?} vs {p_true:?}", predicted.own.p);
            assert!((predicted.own.v[l] - v_true[l]).abs() < 1e-12, "{:?} vs {v_true:?}", predicted.own.v);
        }
    }

    #[test]
    fn the_papers_law_is_predicted_to_hold_a_few_milliseconds() {
        let gains = crate::controller::ControlGains {
            k_v: 15.0,
            k_r: 3.0,
            b: 3.0,
            gamma: 2.0,
            k_c: 200.0,
            g_lower: 0.5,
            dead_zone: 0.01,
            sign_eps: 0.0,
            law: crate::controller::ControlLaw::Proof,
            delay_compensation: true,
            robust: None,
        };
        // c_min = (2/0.5)(1 + 50) = 204, ḡ c_min = 408 s⁻¹ > ḡ k_v 3/g̲ = 180.
        let m = predict_margin(&gains, 0.001, 3);
        assert!((m.paper_gain - 408.0).abs() < 1e-9);
        assert!((m.paper_loop_delay - std::f64::consts::FRAC_PI_2 / 408.0).abs() < 1e-15);
        assert!((m.paper_link_latency - (m.paper_loop_delay - 0.001) / 2.0).abs() < 1e-15);
        assert_eq!(m.robust_full_gain_delay, None);
        let robust = crate::controller::ControlGains { robust: Some(settings(None)), ..gains };
        let m = predict_margin(&robust, 0.001, 3);
        // The fixture has ḡ = 1 over g̲ = 0.5: ρ = (1 − 0.5)/2 = 0.25, κ = 2.
        let want = std::f64::consts::FRAC_PI_2 / (2.0 * (0.25 * 204.0f64).max(0.25 * 15.0 * 3.0 / 0.5));
        assert!((m.robust_full_gain_delay.unwrap() - want).abs() < 1e-15);
    }

    #[test]
    fn a_longer_loop_delay_lowers_the_caps_at_once_and_they_recover_slowly() {
        let mut r = DelayRobust::new(RobustSettings { g_upper: 2.0, ..settings(None) }, 0.001, 0.5, 2);
        let at = |t: f64| AgentState { step: 0, t, agent: 1, p: vec![0.0; 2], v: vec![0.0; 2] };
        let b = LeaderBroadcast { step: 0, t: 0.0, e_r: vec![0.0; 2], e_r_dot: vec![0.0; 2], v_r: vec![0.0; 2] };
        let mut caps = |now: f64, age: f64| r.begin(now, &at(now - age), &[], &b, 3.0).0;
        let fresh = caps(1.0, 0.0);
        let late = caps(1.001, 0.02);
        // Loop delay 1 ms → 41 ms: the gains fall by that factor at once.
        assert!((fresh.s_gain / late.s_gain - 41.0).abs() < 1e-9, "{fresh:?} {late:?}");
        assert!(late.sign_eps > fresh.sign_eps && late.k_v < fresh.k_v);
        // Fresh again: half a hold time later the delay is still half-way up.
        let half = caps(1.501, 0.0);
        assert!(half.s_gain < 2.0 * late.s_gain, "{half:?}");
        let later = caps(3.0, 0.0);
        assert_eq!(later.s_gain, fresh.s_gain);
    }
}
