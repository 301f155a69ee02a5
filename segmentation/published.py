"""Published figures printed beside the measured ones in the reports, marked as published.

Tab. 2 rows (method, Jaccard x100, F^w_beta x100), per-class Jaccard x100 (Fig. 3 and Tab. 3,
in label-id order) and Tab. 4 (mean angular error, % within 11.25 / 22.5 / 30 degrees), as
printed in the paper and the works it cites.

Example:
    >>> round(sum(PUBLISHED_PER_CLASS["M2F-AFF (published)"]) / 7, 2) == M2F_AFF_MEAN
    True
"""

from __future__ import annotations

PUBLISHED_TAB2: tuple[tuple[str, str, str], ...] = (
    ("CNN [3]", "57.44", "—"),
    ("AffordanceNet [10]", "63.33", "—"),
    ("DRNAtt [14]", "69.50", "—"),
    ("DeepLabV3 [7]", "70.19", "79.36"),
    ("M2F-AFF [3] (previous best)", "75.86", "—"),
    ("Paper: ours (multi-task, w/ normals, 3 seeds)", "80.29 ± 0.29", "86.07 ± 0.21"),
    ("Paper: ours (multi-task, w/o normals, 1 seed)", "82.92", "87.79"),
)
PUBLISHED_PER_CLASS: dict[str, tuple[float, ...]] = {
    "M2F-AFF (published)": (68.73, 87.43, 56.52, 85.57, 66.72, 79.42, 86.66),
    "DeepLabV3 (paper)": (64.99, 77.69, 40.88, 71.51, 73.58, 77.61, 85.06),
    "Paper: ours w/ normals": (71.77, 87.00, 60.72, 86.89, 85.31, 83.26, 87.10),
    "Paper: ours w/o normals": (72.98, 88.44, 70.61, 88.47, 86.37, 86.14, 87.42),
}
M2F_AFF_MEAN = 75.86
PUBLISHED_TAB4 = ("Paper: ours", 21.65, 24.1, 62.7, 79.3)
