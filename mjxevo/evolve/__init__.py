"""Host-side evolutionary operators on body genotypes (see ``operators`` for the design)."""

from mjxevo.evolve.operators import (  # noqa: F401
    MUTATIONS,
    Offspring,
    crossover,
    crossover_with_bounds,
    initial_population,
    make_offspring,
    mutate,
    mutate_controller_genes,
    select_parent_pairs,
    select_survivors,
    tournament,
)
