"""mjxevo: evolving modular robots with lifetime learning on batched MuJoCo MJX / MuJoCo C."""
