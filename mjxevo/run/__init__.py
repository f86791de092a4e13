"""A run of the study's main job, in rooms: `python -m mjxevo.run` (mjxevo.run.cli).

    config      RunConfig; the flags and --config file layered and checked; UsageError
    state       a run's folder, database meta, checkpoints and resume checks (RunState)
    progress    progress lines and the ETA
    generation  one generation: plan, evaluate, record, commit
    backends    which simulator a run uses, and its state in a checkpoint
    group       the lockstep group of runs that share every rollout (run_group)
    resume      --resume: the stored runs of a folder, checked and regrouped
    cli         the parser, main, and the summary at the end

This package re-exports the rooms' names, so that ``from mjxevo.run import main`` and
``mjxevo.run.RunConfig`` keep working; code inside mjxevo imports from the rooms by name.
"""

from mjxevo.run.backends import (  # noqa: F401
    backend_state,
    calibration_sample,
    decide_backends,
    group_backend,
    initial_bodies,
    restore_backend,
    sim_settings,
    stored_decision,
    stream_backends,
)
from mjxevo.run.cli import build_parser, main, summary_lines  # noqa: F401
from mjxevo.run.config import (  # noqa: F401
    DERIVED_CONFIG_KEYS,
    EXIT_USAGE,
    HOST_KEYS,
    RUN_LISTS,
    SECTION_TYPES,
    SHORTHANDS,
    TOP_LEVEL_FILE_KEYS,
    Given,
    Request,
    RunConfig,
    UsageError,
    build_config,
    configs_from_args,
    default_generations,
    load_config_file,
    parse_int_list,
    read_request,
    with_values,
)
from mjxevo.run.generation import (  # noqa: F401
    GenerationPlan,
    GenerationRecord,
    commit_generation,
    evaluate_group,
    evaluations_per_body,
    generation_rng,
    learning_steps,
    plan_generation,
    record_generation,
    row_backends,
    write_generation,
)
from mjxevo.run.group import run_group, step_generation  # noqa: F401
from mjxevo.run.progress import ETA_WINDOW, PROGRESS_EVERY_S, Progress, hms  # noqa: F401
from mjxevo.run.resume import resume_configs, resume_groups  # noqa: F401
from mjxevo.run.state import (  # noqa: F401
    RESUMABLE_CHANGES,
    Member,
    RunState,
    StoredRun,
    check_folder,
    config_differences,
    check_output_file,
    latest_checkpoint,
    make_folder,
    save_checkpoint,
    stored_run,
)

# The names these had when the run was one module (tests and older callers use them).
_hms = hms
_SECTION_TYPES = SECTION_TYPES
_TOP_LEVEL_FILE_KEYS = TOP_LEVEL_FILE_KEYS
