"""The tables of a run's SQLite database (``SCHEMA_SQL`` is the authority;
``SCHEMA_VERSION`` is stored in ``meta``), their column lists and the query of the best
fitness per generation; mjxevo.store.database reads and writes them.

- ``meta(key TEXT PRIMARY KEY, value TEXT)``: ``schema_version``, ``mjxevo_version``,
  ``mujoco_version``, ``mujoco_mjx_version``, ``jax_version``, ``jaxlib_version`` and, where
  installed, ``warp_lang_version`` (the
  versions the run was started with; databases written before 2026-12-25 have none),
  ``config`` (the run's configuration JSON), ``seed``; callers may add more keys.
- ``individuals``: one row per evaluated body.  ``id`` is assigned by the caller (the
  evolution loop numbers bodies 0, 1, 2, ... in creation order); ``generation`` is the
  generation it was created in (0 = initial population); ``parent1``/``parent2`` are
  individual ids (NULL for the initial population); ``mutation`` is add / remove /
  switch / none (NULL for generation 0); ``genotype`` is ``Body.to_json()``;
  ``n_modules``, ``n_hinges``, ``learn_dim`` describe it; ``fitness`` is the best sample;
  ``n_evaluations`` counts function evaluations spent on it; ``learned_params`` is the
  JSON list of the best sample's parameters; ``nonfinite`` counts its non-finite
  evaluations; ``backend`` names the simulator that evaluated it.
- ``samples(individual_id, sample_index, fitness, params)``: every learning (BO) sample
  in evaluation order; ``params`` is a JSON list.
- ``population(generation, individual_id, position)``: the population *after* selection
  of each generation; ``position`` keeps its list order (an addition to the brief's
  two columns, so that ``load_population`` returns the population in stored order
  without relying on rowids).
- ``generations``: per generation, cumulative ``evaluations`` and ``bodies`` evaluated so
  far, best / mean / median fitness of that generation's population, ``bound_hits``
  (offspring that hit ``max_modules``) and ``nonfinite`` evaluations in that generation.
- ``timing(generation, wall_s, evals_per_s, compiles)``: non-deterministic.
- ``audit`` (issue 21, `mjxevo.audit`): per audited generation (a run's final one) and
  elite (``rank`` 0 = the fittest by stored fitness): its ``stored`` fitness and its fitness
  re-simulated by MuJoCo C under the run's own physics (``replay``), the same with the spawn
  1e-6 m higher (``own_perturbed``) and under the ``reference`` preset, with each
  simulation's CPU seconds (``*_cpu_s``); ``audit_runs(generation, settings, wall_s,
  workers)``: what was simulated (JSON) and what it took.  Non-deterministic (CPU
  seconds).  Added without a schema version change: ``CREATE TABLE IF NOT EXISTS`` adds
  them to an older database when it is next opened, and readers of a database opened
  read-only check that they exist.
- ``rescore`` (issue 36, `mjxevo.rescore`): whole populations re-scored under the
  ``reference`` preset by MuJoCo C, each member with its learned controller: per
  (``generation``, ``individual_id``) its ``position`` in that generation's population, its
  ``stored`` fitness (the run's physics) and its ``reference`` fitness with the CPU seconds it
  took (``reference_cpu_s``); ``rescore_runs(generation, purpose, members, settings)``: which
  generations are re-scored and why (``claims``: the first generation with the claims'
  evaluation count, figure 3's; ``last``: the run's last generation), how many members the
  population has (complete when it has as many ``rescore`` rows) and the physics (JSON).
  Written row by row as the simulations finish, so that a killed re-score resumes with the
  rows it lacks.  Non-deterministic (CPU seconds); added like the audit tables, without a
  schema version change.
  Two runs with the same seed and configuration give identical rows in every other table
  (``dump_deterministic``); only ``timing``, the audit and the rescore tables may differ.
"""

SCHEMA_VERSION = 1

SCHEMA_SQL = """
CREATE TABLE IF NOT EXISTS meta (
    key   TEXT PRIMARY KEY,
    value TEXT
);
CREATE TABLE IF NOT EXISTS individuals (
    id             INTEGER PRIMARY KEY,
    generation     INTEGER NOT NULL,
    parent1        INTEGER NULL,
    parent2        INTEGER NULL,
    mutation       TEXT,
    genotype       TEXT NOT NULL,
    n_modules      INTEGER,
    n_hinges       INTEGER,
    learn_dim      INTEGER,
    fitness        REAL,
    n_evaluations  INTEGER,
    learned_params TEXT,
    nonfinite      INTEGER,
    backend        TEXT
);
CREATE INDEX IF NOT EXISTS individuals_generation ON individuals(generation);
CREATE TABLE IF NOT EXISTS samples (
    individual_id INTEGER NOT NULL,
    sample_index  INTEGER NOT NULL,
    fitness       REAL,
    params        TEXT,
    PRIMARY KEY (individual_id, sample_index)
);
CREATE TABLE IF NOT EXISTS population (
    generation    INTEGER NOT NULL,
    individual_id INTEGER NOT NULL,
    position      INTEGER NOT NULL,
    PRIMARY KEY (generation, individual_id),
    UNIQUE (generation, position)
);
CREATE TABLE IF NOT EXISTS generations (
    generation     INTEGER PRIMARY KEY,
    evaluations    INTEGER,
    bodies         INTEGER,
    best_fitness   REAL,
    mean_fitness   REAL,
    median_fitness REAL,
    bound_hits     INTEGER,
    nonfinite      INTEGER
);
CREATE TABLE IF NOT EXISTS timing (
    generation  INTEGER PRIMARY KEY,
    wall_s      REAL,
    evals_per_s REAL,
    compiles    INTEGER
);
CREATE TABLE IF NOT EXISTS audit (
    generation          INTEGER NOT NULL,
    individual_id       INTEGER NOT NULL,
    rank                INTEGER NOT NULL,
    stored              REAL,
    replay              REAL,
    own_perturbed       REAL,
    reference           REAL,
    replay_cpu_s        REAL,
    own_perturbed_cpu_s REAL,
    reference_cpu_s     REAL,
    PRIMARY KEY (generation, individual_id)
);
CREATE TABLE IF NOT EXISTS audit_runs (
    generation INTEGER PRIMARY KEY,
    settings   TEXT,
    wall_s     REAL,
    workers    INTEGER
);
CREATE TABLE IF NOT EXISTS rescore (
    generation      INTEGER NOT NULL,
    individual_id   INTEGER NOT NULL,
    position        INTEGER NOT NULL,
    stored          REAL,
    reference       REAL,
    reference_cpu_s REAL,
    PRIMARY KEY (generation, individual_id)
);
CREATE TABLE IF NOT EXISTS rescore_runs (
    generation INTEGER PRIMARY KEY,
    purpose    TEXT,
    members    INTEGER,
    settings   TEXT
);
"""

TABLES = ("meta", "individuals", "samples", "population", "generations", "timing", "audit", "audit_runs", "rescore", "rescore_runs")
DETERMINISTIC_TABLES = ("meta", "individuals", "samples", "population", "generations")

BEST_PER_GENERATION_SQL = (
    "SELECT p.generation, MAX(i.fitness) AS best_fitness "
    "FROM population AS p JOIN individuals AS i ON i.id = p.individual_id "
    "GROUP BY p.generation ORDER BY p.generation"
)

INDIVIDUAL_COLUMNS = (
    "id",
    "generation",
    "parent1",
    "parent2",
    "mutation",
    "genotype",
    "n_modules",
    "n_hinges",
    "learn_dim",
    "fitness",
    "n_evaluations",
    "learned_params",
    "nonfinite",
    "backend",
)
STATS_COLUMNS = ("evaluations", "bodies", "best_fitness", "mean_fitness", "median_fitness", "bound_hits", "nonfinite")
TIMING_COLUMNS = ("wall_s", "evals_per_s", "compiles")
AUDIT_COLUMNS = ("individual_id", "rank", "stored", "replay", "own_perturbed", "reference",
                 "replay_cpu_s", "own_perturbed_cpu_s", "reference_cpu_s")
RESCORE_COLUMNS = ("individual_id", "position", "stored", "reference", "reference_cpu_s")
