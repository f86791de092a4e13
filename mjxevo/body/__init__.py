"""Body genotypes (module trees), their physics description (MJCF) and terrains."""

from mjxevo.body.genotype import (  # noqa: F401
    BRICK,
    CHILD_FACES,
    CORE,
    CORE_FACES,
    HINGE,
    Body,
    Module,
    PlacedModule,
    add_random_module,
    random_body,
    random_genes,
    random_module,
)
