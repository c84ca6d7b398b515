"""A law of your own instead of the paper's: agent --id (default 2) ignores
the project's u_i and sends a plain distance-gradient PD law,

    u_i = -k_p sum_j (|p_ij| - d_ij) p_ij / |p_ij| - k_d (v_i - v_r) + k_e e_r,

in a live run of the six double integrators of
scenarios/hexagon-double-integrator.toml (real plant, leader and agents
over Zenoh; the other agents keep the paper's law). Prints the formation
error at the end.

    python crates/formation-py/examples/replace_law.py --horizon 5
"""

import numpy as np

from _live import arguments, live_run

K_P, K_D, K_E = 4.0, 3.0, 2.0


def gradient_pd(inputs, u):
    p, v = inputs["p"], inputs["v"]
    push = np.zeros_like(p)
    for n in inputs["neighbors"]:
        pij = p - n["p"]
        dist = np.linalg.norm(pij)
        push += (dist - n["distance"]) * pij / dist
    return -K_P * push - K_D * (v - inputs["v_r"]) + K_E * inputs["e_r"]


if __name__ == "__main__":
    a = arguments(__doc__.splitlines()[0], "hexagon-double-integrator.toml")
    run = live_run(a.formation, a.scenario, a.id, gradient_pd, a.horizon)
    m = run.summary["metrics"]
    print(f"agent {a.id} on a gradient PD law: final ADE {m['final_ade']:.3e}, final |e_r| {m['final_e_r']:.3e}, "
          f"{len(run.timeseries['t'])} rows")
