"""input_guard: checks of untrusted inputs shared by adi_prep and roadseg_model (numpy and h5py only).

Modules: ``limits`` (the documented size limits of caches and images), ``names`` (the character set of every
string that becomes a file name, and ``output_path``: the one join of an output name under an output folder),
``cache`` (``validate_cache``: a cache's declared shapes, dtypes, chunking, counts, storage and links checked
against docs/architecture.md's cache format before anything is read). Neither package imports the other; both
import this one (tests/test_import_contract.py).
"""

from input_guard.cache import CacheLayout, validate_cache
from input_guard.errors import UntrustedInputError
from input_guard.limits import MAX_FRAMES, MAX_IMAGE_PIXELS, MAX_IMAGE_SIDE, MAX_NAME_LENGTH, check_image_size
from input_guard.names import check_name, output_path

__all__ = [
    "MAX_FRAMES",
    "MAX_IMAGE_PIXELS",
    "MAX_IMAGE_SIDE",
    "MAX_NAME_LENGTH",
    "CacheLayout",
    "UntrustedInputError",
    "check_image_size",
    "check_name",
    "output_path",
    "validate_cache",
]
