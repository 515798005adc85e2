"""The run directory's format, version 2, in one package: what the writer writes, `audit` checks and `models` reads.

- `schema`: the typed contract (pydantic models of the manifest, the cycle record and the event; enums of event
  kinds, invalid reasons and run states);
- `validity`: when a cycle is valid, the one set of rules the engine and `audit` both judge with;
- `layout`: paths, atomic writes, the hash-chained event log, committing a cycle;
- `loads`: the load samples as stored (ADC codes and the pacer's time base) and the reader of kg and volts;
- `npz`: a fast reader of `loads.npz` bytes;
- `index`: `cycles.parquet`, the table of every scalar of the records;
- `migrate`: a version-2 copy of a version-1 run.

docs/run-format.md describes every file and field.
"""

from orchestrator.runformat.layout import FORMAT_VERSION, READ_VERSIONS

__all__ = ["FORMAT_VERSION", "READ_VERSIONS"]
