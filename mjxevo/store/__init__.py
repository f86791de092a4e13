"""Run storage: one SQLite database per run (see ``database`` for the schema and queries)."""

from mjxevo.store.database import (  # noqa: F401
    BEST_PER_GENERATION_SQL,
    DETERMINISTIC_TABLES,
    SCHEMA_SQL,
    SCHEMA_VERSION,
    TABLES,
    TIMED_COLUMNS,
    RunDatabase,
    library_versions,
    table_rows,
    version_key,
)
