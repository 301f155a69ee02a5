"""``probe extract``'s config: what to extract, from which model, into which store folder.

:class:`ExtractConfig` lives here, beside the extraction it configures, so the orchestrator
(:mod:`probing.extract.orchestrator`) reads it without importing the other stage configs;
:mod:`probing.config` nests it in :class:`~probing.config.RunConfig` and users import it from
there. Every field declares its flag (``affprobe.config.option``); the config is written to the
store's ``run.json``.

Example:
    >>> ExtractConfig(model="tiny", out="runs/tiny", pool="max").validate()
    Traceback (most recent call last):
    ...
    ValueError: unknown pool 'max'; expected one of last, mean
    >>> ExtractConfig(model="minilm", out="o").for_kind("encoder").pool
    'mean'
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from affprobe.config import argument_type, check_numbers, device_option, dtype_option, option
from affprobe.device import check_device, check_dtype
from probing.families import VISION_KINDS, default_conditions, default_pool
from probing.flags import MODEL_METAVAR, parse_conditions, parse_image_transform
from probing.models import REGISTRY
from probing.samples import CONDITIONS, OPTIONAL_CONDITIONS, check_condition, condition_has_image
from probing.transforms import CHOICES_TEXT, check_image_transform
from probing.vocab import POOLS, at_least, check_pool
from prompts.splits import HELD_OUT_GROUPS, check_split_kind


@dataclass
class ExtractConfig:
    """What ``probe extract`` does; written to the store's ``run.json``."""

    model: str = option(
        "tiny", required=True, metavar=MODEL_METAVAR,
        help=f"registry name ({', '.join(REGISTRY)}), a checkpoint folder, or owner/name",
    )
    checkpoint: str | None = option(
        None, metavar="PATH", help="read the model from this local folder"
    )
    out: str | None = option(
        None, required=True, metavar="DIR",
        help="the store folder (created; a compatible partial run in it is resumed)",
    )
    conditions: tuple[str, ...] | None = option(
        None, parse=parse_conditions, metavar="LIST",
        help=f"comma-separated, of {', '.join(CONDITIONS + OPTIONAL_CONDITIONS)} (default: "
        f"{','.join(CONDITIONS)}; instruction_only for a text-only model)",
    )
    concepts: str | None = option(
        None, metavar="FILE",
        help="a concept set (.csv or .jsonl: instruction, label, group, image or object; "
        "prompts.concepts); default: the paper's affordance set",
    )
    lexicon: str | None = option(
        None, metavar="FILE",
        help="refuse instructions holding a word of any label's list in FILE (lines 'label: "
        "word word ...'), in any inflection",
    )
    split: str = option(
        "phrase", parse=argument_type(check_split_kind), metavar="KIND",
        help="the split the concept set is checked for before the model loads (phrase, "
        "column:NAME or instance; probe sweep chooses the one it fits on)",
    )
    held_out_groups: int = option(
        HELD_OUT_GROUPS, metavar="K", interval="[1, inf)",
        help="groups the phrase split holds out of each (object, label); the paper's 3 of each "
        "pair's 10 phrasings",
    )
    images: str | None = option(
        None, metavar="DIR", help="a UMD-layout folder (default: the embedded synthetic set)"
    )
    per_category: int = option(4, metavar="N", help="images picked per category",
                               interval="[1, inf)")
    image_transform: str | None = option(
        None, parse=parse_image_transform, metavar="NAME",
        help=f"resize each image before the processor sees it: {CHOICES_TEXT} "
        "(probing.transforms); default: the model's own (psi0: psi0-he; qwen3-vl-2b: native)",
    )
    dtype: str = dtype_option("the model's dtype")
    device: str = device_option("where the model runs (cuda means cuda:LOCAL_RANK under "
                                "torchrun)")
    batch_size: int = option(8, metavar="N", help="inputs per forward pass")
    pool: str | None = option(
        None, choices=POOLS,
        help="last: the last prompt token (the paper's); mean: the mean over the prompt's tokens "
        "(default: last; mean for a text encoder such as minilm)",
    )
    resume: bool = option(
        True, help="continue a compatible partial run in the store folder; --no-resume starts over"
    )
    allow_download: bool = option(False, help="fetch missing checkpoints from the Hugging Face hub")
    allow_pickle: bool = option(
        False, help="accept a folder holding only pickled (.bin) weights; only for trusted ones"
    )
    trust_remote_code: bool = option(
        False, help="run model and processor code shipped in the checkpoint folder (a model "
        "type transformers does not know); only for trusted ones",
    )
    threads: int | None = option(
        None, metavar="N",
        help="torch CPU threads (default: one on CPU for hidden size < 512, else torch's)",
    )

    def __post_init__(self) -> None:
        if self.conditions is not None:
            self.conditions = tuple(self.conditions)

    def validate(self) -> ExtractConfig:
        """Raise ``ValueError`` naming the first setting that cannot run; else ``self``."""
        check_numbers(self)
        if not self.model:
            raise ValueError("no model given")
        if not self.out:
            raise ValueError("no store folder given (out)")
        if self.conditions is not None and not self.conditions:
            raise ValueError("no conditions given")
        for condition in self.conditions or ():
            check_condition(condition)
        check_dtype(self.dtype)
        check_device(self.device)
        if self.image_transform is not None:
            check_image_transform(self.image_transform)
        if self.pool is not None:
            check_pool(self.pool)
        at_least("batch_size", self.batch_size, 1)
        at_least("threads", self.threads, 1)
        return self

    def for_kind(self, kind: str) -> ExtractConfig:
        """This config with the model's defaults filled in (:mod:`probing.families`: the
        conditions and pooling of a model of ``kind``); ``ValueError`` when a text-only model is
        asked for a condition showing an image."""
        conditions = self.conditions or default_conditions(kind)
        bad = [c for c in conditions if condition_has_image(c)]
        if kind not in VISION_KINDS and bad:
            raise ValueError(
                f"model {self.model!r} is text-only ({kind}): it runs instruction_only, not "
                f"{', '.join(bad)}; pass --conditions instruction_only"
            )
        return dataclasses.replace(self, conditions=tuple(conditions),
                                   pool=self.pool or default_pool(kind))
