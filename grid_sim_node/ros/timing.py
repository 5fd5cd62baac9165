"""Every wall-clock constant of the ROS adapters, in one place, with units.

The ones a deployment may tune are node parameters (``match_timeout_s``, ``neighbour_timeout_s``,
``diagnostics_period_s``, declared in :func:`grid_sim_node.ros.common.declare_common` and the nodes);
these are the defaults of those parameters and the fixed polling periods. A wait that depends on
another one is derived from it here, not written down twice.
"""

from __future__ import annotations

# defaults of node parameters (steady clock, s)
MATCH_TIMEOUT_S = 20.0  # activation waits this long for the round's subscribers to match
NEIGHBOUR_TIMEOUT_S = 1.0  # a zone passes over a neighbour silent for this long (below ROUND_DEADLINE_S)
ROUND_DEADLINE_S = 2.0  # the plant closes a round without the setpoints still missing after this (fallback)
RESEND_AFTER_S = 0.25  # the plant repeats a late round's opening messages every this long (below ROUND_DEADLINE_S)
PLANT_TIMEOUT_S = 10.0  # a controller that hears no measurement for this long reports the plant lost
CATCH_UP_S = 0.3  # a plant heard again: its newest measurement within this is followed (> RESEND_AFTER_S)
DIAGNOSTICS_PERIOD_S = 1.0  # at most one OK diagnostics report per this wall time (diagnostic_updater's 1 Hz)

# fixed polling periods (steady clock, s)
MATCH_POLL_S = 0.01  # how often activation re-checks matched subscribers
STOP_POLL_S = 0.1  # how often a node process checks for SIGINT/SIGTERM
NEIGHBOUR_CHECK_S = 0.05  # how often a controller checks its deadlines (neighbours, the plant's watchdog)
DEADLINE_CHECK_S = 0.05  # how often the plant checks its round deadline
START_CHECK_S = 0.05  # how often the plant checks that every round topic has its subscribers
START_SETTLE_S = 0.5  # graph presence is not yet a DDS match everywhere: the plant waits this long more
UNCONTROLLED_PACE_S = 0.005  # mode none: one period per tick (the recorder keeps up)
PACED_CLOCK_S = 0.1  # real-time mode: /clock is published this often between period starts
DISCOVERY_SCAN_S = 0.5  # how often the recorder scans the graph for new topics of the feeder
FLUSH_TIMEOUT_S = 5.0  # at exit, how long a node waits for its reliable messages to be acknowledged
BAG_FLUSH_S = 2.0  # default of the recorder's flush_interval_s: a SIGKILL loses at most this much of the run

# bringup (wall clock, s)
RECORDER_READY_TIMEOUT_S = 60.0  # the recorder's subscriptions must appear in the graph within this
SERVICE_TIMEOUT_S = 30.0  # a lifecycle service must appear within this
GET_STATE_ANSWER_S = 2.0  # a get_state question not answered by then is asked again (a node started again)
DRAIN_S = 2.0  # after the last period summary: the recorder drains the final messages
STOP_TIMEOUT_S = 10.0  # a process that ignores SIGINT this long is killed
TRANSITION_MARGIN_S = 10.0  # a transition may take this long beyond what the node itself waits


def transition_timeout_s(match_timeout_s: float) -> float:
    """How long bringup waits for a lifecycle transition: activation itself may wait ``match_timeout_s``."""
    return match_timeout_s + TRANSITION_MARGIN_S
