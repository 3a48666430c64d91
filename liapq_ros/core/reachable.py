"""
LIAPQ's set of unsolved joint states reachable from s0 through Tr, maintained between trials.

:class:`ReachableStates` serves :meth:`LabeledAdaptivePlayQLearner.propose_start_state`
(SPEC section 4: the next trial's start state); it reads the learner's records, labels and
greedy successors and keeps no value of its own.
"""

from __future__ import annotations

import heapq

from .protocol import NO_STATE


class ReachableStates:
    """
    The unsolved joint states reachable from s0 through Tr, kept up to date between trials.

    This is the set :meth:`LabeledAdaptivePlayQLearner.reachable_states` would search,
    maintained incrementally because a new search after every trial costs more than the
    trial itself. The graph: every *expanded* state (reached, unsolved, non-terminal) has
    edges to its Tr-successors under its greedy action; solved and terminal states are
    leaves. Between two trials the edges change only at the states the learner updated
    (``changed_states``, filled by ``observe``) and at the states that got labeled (labels are
    only ever added). :meth:`update` applies those changes:

    * added edges: search forward from their new targets;
    * removed edges (and states that became leaves): every reached state keeps the state
      it was first reached from (``parent``, s0 has none), so the reached states form a
      tree of edges rooted at s0. Removing an edge that is not a tree edge takes no state's
      tree path away. Removing the tree edge into t may: the states that may have lost
      their path from s0 are t's subtree (the set A, over the old edges). The states
      outside A keep their tree paths. A is taken out, and a state of A comes back if some
      expanded state outside A (its predecessors are kept in ``predecessors``) still has
      an edge to it, with a forward search from those that gives every state it reaches
      its new parent. (Taking out every state reachable from a removed edge's target is
      also right, but on small games that is most of the set after almost every trial.)

    The least-updated expanded state comes from a heap of (updates, state) entries with
    stale entries dropped when they reach the top, so the proposal is the same as the
    minimum over (updates, state) of the searched set.
    """

    def __init__(self, learner):
        # learner: the core.learner.LabeledAdaptivePlayQLearner it serves (not imported: that
        # module imports this one).
        self.learner = learner
        self.expanded: dict[int, tuple[int, ...]] | None = None   # None: search from scratch
        self.reached: set[int] = set()
        self.predecessors: dict[int, set[int]] = {}     # state -> expanded states with an edge to it
        self.parent: dict[int, int] = {}                # reached state -> the one it was reached from (tree)
        self.heap: list[tuple[int, int]] = []
        self.changed_states: set[int] = set()
        self.solved_id, self.solved_size = 0, 0

    # -- queries ---------------------------------------------------------------------------
    def least_updated(self) -> tuple[int, int]:
        """(state, updates) of the least-updated expanded state, ties to the lowest index."""
        self.update()
        expanded, heap, records = self.expanded, self.heap, self.learner.records
        while heap:
            count, state = heap[0]
            if state in expanded:
                record = records.get(state)                     # self._updates(state), inlined
                if (0 if record is None else record.total_updates) == count:
                    return state, count
            heapq.heappop(heap)
        return NO_STATE, 0      # not reached: s0 is expanded while it is unsolved

    def _updates(self, state: int) -> int:
        record = self.learner.records.get(state)
        return 0 if record is None else record.total_updates

    # -- maintenance -----------------------------------------------------------------------
    def rebuild(self) -> None:
        learner = self.learner
        order, expanded = learner._search_reachable()
        predecessors: dict[int, set[int]] = {}
        parent: dict[int, int] = {}
        start = learner.game.start_state
        for state in order:                     # breadth-first: a parent comes before its children
            for nxt in expanded.get(state, ()):
                predecessors.setdefault(nxt, set()).add(state)
                if nxt not in parent and nxt != start:
                    parent[nxt] = state
        self.expanded, self.reached, self.predecessors, self.parent = expanded, set(order), predecessors, parent
        self._rebuild_heap()
        self.changed_states.clear()
        self.solved_id, self.solved_size = id(learner.solved), len(learner.solved)

    def _rebuild_heap(self) -> None:
        updates = self._updates
        self.heap = [(updates(state), state) for state in self.expanded]
        heapq.heapify(self.heap)

    def update(self) -> None:
        """Bring the reachable set up to date with the changed states and the new labels."""
        learner = self.learner
        solved, expanded = learner.solved, self.expanded
        if (expanded is None or id(solved) != self.solved_id or len(solved) < self.solved_size
                or "summary" in learner.__dict__ or "tr_successors" in learner.__dict__):
            self.rebuild()      # first use, labels replaced, or Tr replaced on the instance (tests)
            return
        heap, records = self.heap, learner.records
        # (state, old successors, new successors); a newly solved state has none left.
        changes: list[tuple[int, tuple[int, ...], tuple[int, ...]]] = []
        if len(solved) != self.solved_size:
            changes.extend((s, expanded[s], ()) for s in solved.intersection(expanded))
            self.solved_size = len(solved)
        greedy_successors, push = learner._greedy_successors, heapq.heappush
        for state in self.changed_states:
            old = expanded.get(state)
            if old is None:
                continue        # not reached (or a leaf): its edges are not followed
            record = records.get(state)
            if record is None:
                push(heap, (0, state))
                if state in solved:
                    continue
                new = ()
            else:
                push(heap, (record.total_updates, state))
                if state in solved:
                    continue    # in ``changes`` already
                cached = record.greedy_successors      # learner.tr_successors(state), inlined
                new = (cached if cached is not None else greedy_successors(record))[1]
            if new != old:
                changes.append((state, old, new))
        self.changed_states.clear()
        if not changes:
            return
        parent = self.parent
        cut: list[int] = []             # the targets of removed tree edges
        added: list[tuple[int, int]] = []
        for state, old, new in changes:
            cut.extend(t for t in old if t not in new and parent.get(t) == state)
            added.extend((state, t) for t in new if t not in old)
        lost = self._subtrees(cut) if cut else set()      # the set A, over the old edges
        predecessors = self.predecessors
        for state, old, new in changes:
            for t in old:
                if t not in new:
                    predecessors[t].discard(state)
            for t in new:
                if t not in old:
                    predecessors.setdefault(t, set()).add(state)
            if state in solved:
                del expanded[state]
            else:
                expanded[state] = new
        reached = self.reached
        for state in lost:
            reached.discard(state)
            del parent[state]
            successors = expanded.pop(state, None)
            if successors is not None:
                for t in successors:
                    predecessors[t].discard(state)
        # s0 is never in A (it is the root): every predecessor left is expanded outside A, reached.
        frontier = [(state, next(iter(sources))) for state in lost if (sources := predecessors.get(state))]
        frontier.extend((t, state) for state, t in added if t not in reached and state in expanded)
        self._search_from(frontier)
        for state in lost:
            if state not in reached and not predecessors.get(state, True):
                del predecessors[state]
        if len(heap) > 4 * len(expanded) + 64:
            self._rebuild_heap()

    def _subtrees(self, roots: list[int]) -> set[int]:
        """Return the states of the tree (``parent``, the current edges) below and at ``roots``."""
        expanded, parent = self.expanded, self.parent
        subtrees: set[int] = set()
        stack = list(roots)
        while stack:
            state = stack.pop()
            if state not in subtrees:
                subtrees.add(state)
                stack.extend(t for t in expanded.get(state, ()) if parent.get(t) == state)
        return subtrees

    def _search_from(self, frontier: list[tuple[int, int]]) -> None:
        """Add the unreached states reachable from ``frontier`` (pairs: a state, the reached state it comes from)."""
        learner = self.learner
        solved, terminal = learner.solved, learner._terminal
        expanded, reached, predecessors, heap = self.expanded, self.reached, self.predecessors, self.heap
        parent = self.parent
        updates = self._updates
        stack = frontier
        while stack:
            state, via = stack.pop()
            if state in reached:
                continue
            reached.add(state)
            parent[state] = via
            if state in solved or state == terminal:
                continue
            successors = expanded[state] = learner.tr_successors(state)
            heapq.heappush(heap, (updates(state), state))
            for t in successors:
                predecessors.setdefault(t, set()).add(state)
                if t not in reached:
                    stack.append((t, state))
