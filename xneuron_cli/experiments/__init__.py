"""The paper's experiments, rerun on any policy: evaluation suites (``suites``: the locating comparison in
``locating``, judged by ``judging``, with ``stats``' intervals; the tables in ``tables``), the control experiments
(``control``: the scripted ``commanders`` in ``shared_control``, Fig. 3, and through the ``course``, Table I), and
the precise-edits table (``precision``)."""
