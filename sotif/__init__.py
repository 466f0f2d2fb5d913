"""sotif: online SOTIF risk monitoring, quantification and mitigation for autonomous driving.

The top-level names are the perception core of Peng et al.: SOTIF entropy (eq 3), the partial
detection penalty (eq 4), the uncertainty level (eq 5), and BSAS-excl merging of T members'
detections into ensemble objects (Algorithm 1, eq 2). Heavier stages live in the subpackages.
"""

from sotif.errors import InputError
from sotif.quantify.entropy import penalized_entropy, sotif_entropy, uncertainty_level
from sotif.quantify.merge import bsas_excl, merge_members
from sotif.quantify.nms import nms
from sotif.quantify.types import EnsembleObjects, MemberDetections

__version__ = "0.1.0"

__all__ = [
    "EnsembleObjects", "InputError", "MemberDetections", "bsas_excl", "merge_members", "nms",
    "penalized_entropy", "sotif_entropy", "uncertainty_level", "__version__",
]
