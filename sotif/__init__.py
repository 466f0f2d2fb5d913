"""sotif: online SOTIF risk monitoring, quantification and mitigation for autonomous driving.

The top-level names are the perception core of Peng et al.: SOTIF entropy (eq 3), the partial
detection penalty (eq 4), the uncertainty level (eq 5), and BSAS-excl merging of T members'
detections into ensemble objects (Algorithm 1, eq 2). Heavier stages live in the subpackages.
"""

from importlib import metadata as _metadata

from sotif.errors import InputError
from sotif.quantify.entropy import penalized_entropy, sotif_entropy, uncertainty_level
from sotif.quantify.merge import bsas_excl, merge_members
from sotif.quantify.nms import nms
from sotif.quantify.types import EnsembleObjects, MemberDetections

try:
    __version__ = _metadata.version("sotif")
except _metadata.PackageNotFoundError:
    # A source tree put on sys.path without being installed has no metadata to read; a local
    # version (PEP 440) that no release can have says so instead of guessing one.
    __version__ = "0+unknown"

__all__ = [
    "EnsembleObjects", "InputError", "MemberDetections", "bsas_excl", "merge_members", "nms",
    "penalized_entropy", "sotif_entropy", "uncertainty_level", "__version__",
]
