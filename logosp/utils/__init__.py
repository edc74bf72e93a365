"""Small helpers shared by the stages: atomic writes, seeding, argument checks, progress bars."""

from logosp.utils.atomic import atomic_path, atomic_write_bytes, atomic_write_text
from logosp.utils.progress import progress
from logosp.utils.random import check_random_state, derive_seed, int_seed
from logosp.utils.validation import check_int

__all__ = [
    "atomic_path",
    "atomic_write_bytes",
    "atomic_write_text",
    "progress",
    "check_random_state",
    "derive_seed",
    "int_seed",
    "check_int",
]
