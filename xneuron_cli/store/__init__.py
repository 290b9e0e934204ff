"""The run store: one zarr v3 directory per run, one group per step (``zarr_store``), and the typed records of
what each step keeps in its group's attributes (``records``). Layout: docs/store.md."""

from xneuron_cli.store.records import EditResult, RolloutInfo, to_jsonable  # noqa: F401
from xneuron_cli.store.zarr_store import Store  # noqa: F401
