# The single source of truth for every number of the modelled system.
# Units: per unit on base.voltage_kv (line-to-line) and base.power_mva, unless a name says otherwise.
# Sign convention (everywhere in this project): P and Q of a BESS or PV are injections INTO the grid;
# a BESS with p_setpoint_mw < 0 is charging. Loads are consumption (positive = drawn from the grid).
base:
  voltage_kv: 4.8
  power_mva: 1.0

feeder:
  bus_table: feeder_ieee37.csv        # made by config/tools/derive_feeder.py from shared/feeders/ieee37
  # "Modified" IEEE 37 (paper sec. 5): the slack bus 799 (node 1) is held at this voltage. With it,
  # 11 of 37 bus voltages (29.7 %) exceed 1.05 p.u. in the static case without BESS action.
  source_voltage_pu: 1.025

voltage_limits_pu:
  lower: 0.95
  upper: 1.05

pv:                                   # Table 1 of the paper
  nodes: [11, 12, 13, 14, 18, 19, 22, 23, 25, 29, 30, 32, 33, 35]
  rating_mw: 0.3

bess:                                 # nodes from Table 1; ratings are ours (docs/feeder.md)
  nodes: [9, 10, 16, 21, 25, 27, 33]
  p_max_mw: 0.2                       # converter active-power limit, both directions
  s_max_mva: 0.25                     # converter apparent-power rating
  energy_capacity_mwh: 1.5
  soc_min: 0.10                       # Table 1 SoC range
  soc_max: 1.00

zones:                                # one connected zone per BESS node, covering all 37 nodes
  9: [4, 5, 6, 7, 8, 9]               # made by config/tools/derive_zones.py (hop-distance Voronoi)
  10: [10, 11, 12, 13, 23, 24]
  16: [14, 15, 16, 17, 18]
  21: [19, 20, 21, 22]
  25: [1, 2, 3, 25, 26, 28]
  27: [27]
  33: [29, 30, 31, 32, 33, 34, 35, 36, 37]

cost:
  soc_weight_k: 0.6                   # K of eq. (23): W = K * R_bess (see docs/derivation.md)

control:
  period_s: 60.0                      # Table 1 control time step
  stop_voltage_change_pu: 1.0e-5      # Table 1 stop rule: max |V^{n+1} - V^n|
  stop_primal_residual_pu: 1.0e-3     # and the Lagrangian minimiser meets its equalities and bounds to this
  max_iterations: 300
  step_scale: 0.45                    # accelerated mode: fraction of the Jacobi / zone-block step
  voltage_step_scale: 0.09            # accelerated mode: the same fraction for the voltage multipliers. Their rows
                                      # are nearly parallel (every node shares the trunk), so with many of them
                                      # active at once (a flat profile) Jacobi steps add up: stable with all rows
                                      # active iff this times lambda_max of the normalised voltage block of the
                                      # dual Hessian is below 2 (lambda_max 19.7 here: 1.78; docs/derivation.md)
  momentum_across_periods: true       # accelerated mode: keep the Nesterov momentum from one minute to the next
  local_step: true                    # accelerated mode: once the neighbours' packets of a round are in, a zone
                                      # steps its own P, Q and energy multipliers once more with them before its
                                      # minimiser (no extra exchange; the day needs 31 % fewer iterations; two
                                      # or more such steps diverge: docs/derivation.md)
  paper_step_theta: 1.0               # paper_exact mode: constant scalar steps of eqs. (43)-(50), the largest
  paper_step_eta: 1.0e-4              # that keep plain ascent stable on this feeder (1 / max diag R^-1 ~ 4e-4)
  paper_step_mu: 1.0e-4
  paper_step_kappa: 1.0e-4

  dual_bound_factor: 10.0             # the dual iterate is kept in a box of this many times the problem's
                                      # multiplier scale (docs/rounds.md); packets beyond it are rejected
  divergence_residual_pu: 1.0         # a zone whose primal residual exceeds this (a BESS rating is 0.2) has been
                                      # knocked out of convergence: it halves its steps for the rest of the period

fallback:                             # what an inverter does on its own when its controller is lost
  # IEEE 1547-2018 volt-var, Category B default curve: Q (fraction of the apparent-power rating,
  # injection positive) against the BESS's own node voltage; P is held at 0 (within the SoC limits)
  volt_var:
    v_ref_pu: 1.0
    v_pu: [0.92, 0.98, 1.02, 1.08]    # V1..V4
    q_fraction: [0.44, 0.0, 0.0, -0.44]  # Q1..Q4

profiles:
  file: profiles_1min.csv             # made by config/tools/make_profiles.py

cases:
  static:                             # paper sec. 5.1: 12:00, load at 80 % of peak
    minute: 720
    load_fraction: 0.8
    pv_fraction: 1.0
    soc_initial: 0.5
  day:                                # paper sec. 5.2: 24 h at 1-minute periods
    soc_initial: 0.55
  stressed:                           # issue 11: the static and the day case with every PV at pv_scale times
    # pv.rating_mw, so that the upper voltage limit binds at the optimum around noon (neither headline case
    # makes it bind: their optimum keeps V max near 1.047 p.u.). At 1.25 the day's optimum holds 1.05 p.u. for
    # about two hours around noon and the hard problem stays feasible every minute; at 1.5 the static case's
    # hard problem is infeasible (even every BESS absorbing at full rating leaves nodes above 1.05 p.u.).
    pv_scale: 1.25
