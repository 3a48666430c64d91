"""
The lock-step protocol of the ROS graph, without ROS: what each node accepts and answers.

One state machine per kind of node, each with an explicit phase:

* :class:`~.world.WorldProtocol` (:class:`~.world.WorldPhase`): starts the commanded
  trials (without sending their step 0), steps the game when every learner's action for
  the current observation is in (a first action may come before the command: it is
  kept), says an overdue observation again, pauses while a learner is missing;
* :class:`~.learner.LearnerProtocol` (:class:`~.learner.LearnerPhase`): says hello, takes
  a trial's step 0 from its command and answers it with its first action, learns from
  each observation that continues the lock step and answers it (an action, or the
  end-of-trial report), answers a repeat with its cached reply;
* :class:`~.coordinator.CoordinatorProtocol` (:class:`~.coordinator.CoordinatorPhase`):
  starts trial 1 when everyone is there, decides after every trial's reports (halt by
  Definition 3 or a budget, or the next start state), aborts a trial when a peer
  restarts, waits for the policies an evaluation needs.

They take decoded messages (``liapq_ros.core.protocol`` objects), the time and what the
transport knows (who is matched, who is alive), and return what to send; they count what
they drop (:class:`~.drops.Drops`). The ROS nodes (``liapq_ros.nodes``) only carry their
messages; the machines are unit-tested without processes (``test/test_lockstep.py``),
and driven together in one process they give the in-process engine's run.

Where the protocol is meant to grow:

* a learner that acts without learning fits :class:`~.learner.LearnerProtocol` as it is
  (it needs ``handle``, ``stats``, ``config``, ``start_state_solved``, ``num_solved``,
  ``records``, ``expected_utilities``, ``policy_table`` of the object it is given); the
  world returns every observation instead of sending it, so a node can pace them; the
  coordinator drives a referee through ``decide``, ``wants_evaluation``, ``evaluate``,
  ``record_evaluation``, ``summary``, ``flush_records``, ``records`` and ``budget``;
* a new field of a trial command or a report travels in :class:`~.coordinator.StartTrial`
  and ``core.protocol.TrialReport``; an answer that carries more is a field of
  :class:`~.learner.Answer`;
* every dropped message passes :meth:`~.drops.Drops.drop_malformed` or
  :meth:`~.drops.Drops.drop_out_of_protocol` with the reason: the one place to tell a
  foreign sender; peers' liveliness reaches a machine through its ``on_presence``.
"""
