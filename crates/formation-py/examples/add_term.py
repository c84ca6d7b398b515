"""Your own term on top of the paper's law: agent --id (default 2) sends the
project's u_i plus extra damping of its velocity relative to the target's,
-k (v_i - v_r), in a live run of the paper's Example 2 (real plant, leader
and agents over Zenoh). Prints the run's ADE next to the unchanged law's.

    python crates/formation-py/examples/add_term.py --horizon 2
"""

import numpy as np

import formation
from _live import arguments, live_run

K = 0.5  # damping gain, 1/s


def damped(inputs, u):
    return u - K * (inputs["v"] - inputs["v_r"])


if __name__ == "__main__":
    a = arguments(__doc__.splitlines()[0], "paper-example2.toml")
    run = live_run(a.formation, a.scenario, a.id, damped, a.horizon)
    law = formation.sim(a.scenario, horizon=a.horizon)
    print(f"agent {a.id} with -{K}(v - v_r): final ADE {run.summary['metrics']['final_ade']:.3e}, "
          f"paper's law alone {law.summary['metrics']['final_ade']:.3e}")
    print(f"largest change of u{a.id}_x: {np.max(np.abs(run.timeseries[f'u{a.id}_x'] - law.timeseries[f'u{a.id}_x'])):.3e}")
