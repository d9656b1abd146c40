"""The enhance stage: each photo improved before reconstruction, originals untouched.

``adams`` is the local enhancement of Adams et al. on one image, ``noise_aware`` the
method of Aldeeb & Hellwich on a viewpoint's exposures, ``batch`` runs either over a
folder on worker processes; ``preview`` draws the before/after, ``quality`` and
``features`` measure what an enhancement gains.
"""

from .adams import adams_enhance, clahe_continuous
from .batch import BatchResult, default_jobs, run_enhance
from .options import EnhanceOptions, check_group_pattern
from .preview import preview_picture, write_preview

__all__ = ["BatchResult", "EnhanceOptions", "adams_enhance", "check_group_pattern",
           "clahe_continuous", "default_jobs", "run_enhance", "preview_picture", "write_preview"]
