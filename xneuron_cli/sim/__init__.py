"""Simulation: opening an env with its policy (``pair``), exact snapshots and replays of recorded episodes
(``snapshots``), the one branching engine every step uses (``branching``), and where work units run (``units``)."""
