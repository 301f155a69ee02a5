"""Published figures printed beside the measured ones in the reports, each with its source.

Every row or column names where it is printed (the paper's table or figure) and what that cites.
Reference numbers are the paper's: [3] Apicella et al.'s fair re-benchmark of UMD under one
protocol with the **aff-seg-eval** scorer (and their M2F-AFF), [7] DeepLabV3, [10] AffordanceNet,
[14] DRNAtt. The paper's comparison rows are [3]'s fair-protocol scores, re-derived by its
authors from [3]'s released per-image outputs (Sec. 5); its DeepLabV3 row is its own control.

Example:
    >>> round(sum(M2F_AFF.values) / 7, 2) == M2F_AFF_MEAN
    True
    >>> PUBLISHED_TAB2[0].source[:64]
    'paper Tab. 2: the encoder-decoder CNN baseline as scored by [3];'
"""

from __future__ import annotations

from typing import NamedTuple

_FAIR = ("fair-protocol score of [3] (Apicella et al., aff-seg-eval), re-derived by the paper's "
         "authors from [3]'s released per-image outputs (Sec. 5)")


class PublishedRow(NamedTuple):
    """A Tab. 2 / Tab. 5 row: its label, Jaccard x100 and F^w_beta x100 as printed, the source."""

    method: str
    jaccard: str
    fbeta: str
    source: str


class PublishedColumn(NamedTuple):
    """A Tab. 3 column (per-class Jaccard x100, in label-id order) and its source."""

    name: str
    values: tuple[float, ...]
    source: str


PUBLISHED_TAB2: tuple[PublishedRow, ...] = (
    PublishedRow("CNN [3]", "57.44", "—",
                 f"paper Tab. 2: the encoder-decoder CNN baseline as scored by [3]; {_FAIR}"),
    PublishedRow("AffordanceNet [10]", "63.33", "—",
                 f"paper Tab. 2: AffordanceNet [10] (detector + RoI mask branch); {_FAIR}"),
    PublishedRow("DRNAtt [14]", "69.50", "—",
                 f"paper Tab. 2: DRNAtt [14] (dilated residual encoder-decoder with attention); "
                 f"{_FAIR}"),
    PublishedRow("DeepLabV3 [7]", "70.19", "79.36",
                 "paper Tab. 2 (= Tab. 3's mean): the paper's own DeepLabV3-ResNet50 [7] "
                 "control, fully fine-tuned through its pipeline, seed 42 (Sec. 5)"),
    PublishedRow("M2F-AFF [3] (previous best)", "75.86", "—",
                 f"paper Tab. 2: M2F-AFF, Mask2Former adapted to affordances in [3]; {_FAIR}"),
    PublishedRow("Paper: ours (multi-task, w/ normals, 3 seeds)", "80.29 ± 0.29", "86.07 ± 0.21",
                 "paper Tab. 2: its decoder over DINOv2 ViT-B/14-reg, seeds 41/42/43"),
    PublishedRow("Paper: ours (multi-task, w/o normals, 1 seed)", "82.92", "87.79",
                 "paper Tab. 2: its decoder without the normal head, seed 42"),
)

M2F_AFF = PublishedColumn(
    "M2F-AFF (published)", (68.73, 87.43, 56.52, 85.57, 66.72, 79.42, 86.66),
    "paper Fig. 3 (its bars; the text prints only their mean, Tab. 2's 75.86): M2F-AFF of [3], "
    "recomputed by the paper's authors from [3]'s released per-image CSVs")
M2F_AFF_MEAN = 75.86
PUBLISHED_PER_CLASS: tuple[PublishedColumn, ...] = (
    M2F_AFF,
    PublishedColumn("DeepLabV3 (paper)", (64.99, 77.69, 40.88, 71.51, 73.58, 77.61, 85.06),
                    "paper Tab. 3: its DeepLabV3-ResNet50 [7] control, fully fine-tuned, seed 42"),
    PublishedColumn("Paper: ours w/ normals", (71.77, 87.00, 60.72, 86.89, 85.31, 83.26, 87.10),
                    "paper Tab. 3: mean over seeds 41/42/43"),
    PublishedColumn("Paper: ours w/o normals", (72.98, 88.44, 70.61, 88.47, 86.37, 86.14, 87.42),
                    "paper Tab. 3: seed 42"),
)

#: Tab. 4: the label, mean angular error (degrees), % of pixels within 11.25 / 22.5 / 30 degrees.
PUBLISHED_TAB4 = ("Paper: ours", 21.65, 24.1, 62.7, 79.3)
PUBLISHED_TAB4_SOURCE = "paper Tab. 4: its multi-task decoder over DINOv2 ViT-B/14-reg"

#: Tab. 5 rows by isolation regime (``None``: the raw image, the 3-seed headline).
PUBLISHED_TAB5: dict[str | None, PublishedRow] = {
    None: PublishedRow("None (raw image; headline)", "80.29 ± 0.29", "86.07 ± 0.21",
                       "paper Tab. 5: the 3-seed headline of Tab. 2"),
    "oracle": PublishedRow("SAM, oracle GT affordance box", "75.37", "82.95",
                           "paper Tab. 5, seed 42"),
    "gdino-name": PublishedRow("SAM, Grounding DINO, object-name prompt", "75.77", "83.75",
                               "paper Tab. 5, seed 42"),
    "gdino-generic": PublishedRow("SAM, Grounding DINO, generic prompt", "69.55", "78.64",
                                  "paper Tab. 5, seed 42"),
}

#: The backbone ablation of Sec. 6.3 by backbone role (``vit-b``: the main model's backbone,
#: ``vit-s``: its ViT-S counterpart), both with normals at seed 42; F^w_beta is not printed.
PUBLISHED_BACKBONE: dict[str, PublishedRow] = {
    "vit-b": PublishedRow("Paper: ViT-B/14-reg", "80.18", "—",
                          "paper Sec. 6.3: the seed-42 run with normals (\"82.92 Jaccard vs. "
                          "80.18 with it\"; Tab. 2's 80.29 is the 3-seed mean)"),
    "vit-s": PublishedRow("Paper: ViT-S/14-reg", "76.72", "—",
                          "paper Sec. 6.3: \"Substituting ViT-S (5.2M params.) already matches "
                          "M2F-AFF at 76.72 Jaccard, with ViT-B adding +3.5, concentrated in "
                          "scoop and support classes\""),
}
#: Trained parameters as the paper prints them (Sec. 4.1 and 1: 5.6M with ViT-B; Sec. 6.3: 5.2M).
PUBLISHED_PARAMETERS = {"vit-b": "5.6M", "vit-s": "5.2M"}

#: The normals audit of Sec. 4.3: the raw-filtered consistency discrepancy, degrees.
PUBLISHED_AUDIT = {"consistency_raw_deg": 19.2, "consistency_filtered_deg": 15.5}
PUBLISHED_AUDIT_SOURCE = (
    "paper Sec. 4.3: \"its raw-filtered consistency discrepancy is 19.2° unfiltered and 15.5° "
    "after our filter\" (the 5-pixel median), over UMD's depth; Sec. 6.2 compares the 21.65° "
    "model error with the 15.5°")
