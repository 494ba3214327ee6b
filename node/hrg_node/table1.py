"""Table 1 of Pi & Bang (2013), the one source of its values in the project (units in the names).

The emulator's plant and electronics defaults (:mod:`hrg_emulator.config`), the controller's defaults and
its nominal model (:mod:`hrg_controller.config`, :mod:`hrg_controller.loops`, :mod:`hrg_controller.observer`),
the set-points (:mod:`hrg_node.setpoints`) and the rig's fallbacks for the DBC's headroom and quantisation
drift (:mod:`hrg_node.sizing`, ``hrg-run dbc-report``) import them from here; ``scenarios/table1.toml``
writes them out for users (tests/test_table1.py checks that it agrees).  Pure constants, no imports.

Symbols as the paper writes them; docs/equations.md states the units of Table 1.
"""

# The resonator (plant.*).
OMEGA_HZ = 7412.0               # omega / 2 pi: mean resonance frequency [Hz]
SPLIT_HZ = 1.0                  # Delta omega / 2 pi: frequency split [Hz]
Q_FACTOR = 1e5                  # Q: quality factor, 1/tau = omega / (2 Q)
DAMPING_SPLIT_PER_S = -0.02334  # Delta(1/tau): damping split [1/s]
THETA_OMEGA_DEG = -5.0          # theta_omega: frequency axis [deg]
THETA_TAU_DEG = 5.0             # theta_tau: damping axis [deg]
ANGULAR_GAIN = 0.3              # k: angular gain (Bryan factor)

# The operating point (controller.E_cmd, controller.Q_cmd; the cold start at plant.initial.E = E_CMD).
E_CMD = 0.1                     # E_cmd: energy command
Q_CMD = 0.01                    # Q_cmd: quadrature command

# The PI loops of eq. 15 (controller.gains.*): gain K and time constant tau_I [s].
K_E, TAU_E_S = 2e5, 1.7         # amplitude loop
K_Q, TAU_Q_S = 2e5, 1.7         # quadrature loop
K_LI, TAU_LI_S = 5e3, 1.7       # PLL

# The observers of eq. 13 (controller.gains.K1 ... K4).
K1, K2 = 1e4, 1e4               # tau observer
K3, K4 = 1e3, 1e3               # omega observer
