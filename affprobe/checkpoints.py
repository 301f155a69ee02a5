"""Find a checkpoint folder offline: a local path, or a Hugging Face id in the local cache.

Nothing is downloaded unless ``allow_download=True``. When a checkpoint is absent the
error names every place tried, the hub id and the flag that opts into downloading.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path


class CheckpointNotFoundError(FileNotFoundError):
    """A checkpoint is neither a local folder nor in the local Hugging Face cache."""


def _hub_cache() -> str:
    try:
        from huggingface_hub import constants

        return str(constants.HF_HUB_CACHE)
    except Exception:  # pragma: no cover - huggingface_hub always ships with transformers
        return os.path.expanduser("~/.cache/huggingface/hub")


def resolve_checkpoint(
    source: str | os.PathLike[str],
    *,
    subfolder: str | None = None,
    allow_download: bool = False,
    what: str = "checkpoint",
    flag: str = "--allow-download",
    cache_dir: str | os.PathLike[str] | None = None,
    allow_patterns: Sequence[str] | None = None,
) -> Path:
    """Return the local folder holding ``source`` (optionally its ``subfolder``).

    Args:
        source: a local folder, or a Hugging Face repo id such as ``"Qwen/Qwen3-VL-2B-Instruct"``.
        subfolder: a folder inside the repo (e.g. Psi0's ``psi0/pre.fast...``).
        allow_download: fetch from the hub when it is not cached locally.
        what: how to call the thing in the error message.
        flag: the CLI flag that sets ``allow_download``, named in the error.
        cache_dir: a Hugging Face hub cache other than the default one.
        allow_patterns: glob patterns of the repo files to fetch (default: all, or the
            ``subfolder``'s), e.g. ``["*.json", "*.safetensors"]`` to skip pickled and TF copies.

    Example:
        >>> (scratch / "psi0" / "ckpt").mkdir(parents=True)
        >>> resolve_checkpoint(scratch, subfolder="psi0/ckpt") == scratch / "psi0" / "ckpt"
        True
    """
    tried: list[str] = []
    local = Path(source).expanduser()
    if subfolder:
        local = local / subfolder
    if local.is_dir():
        return local
    if local.exists():
        raise FileExistsError(f"{what} {local} is a file; expected a checkpoint folder (its "
                              "config.json and weights)")
    tried.append(f"local folder {local}")

    repo_id = str(source)
    looks_like_hub_id = repo_id.count("/") == 1 and not Path(repo_id).expanduser().exists()
    if looks_like_hub_id:
        from huggingface_hub import snapshot_download

        patterns = [f"{subfolder.strip('/')}/*"] if subfolder else None
        if allow_patterns is not None:
            prefix = f"{subfolder.strip('/')}/" if subfolder else ""
            patterns = [prefix + pattern for pattern in allow_patterns]
        try:
            root = Path(
                snapshot_download(
                    repo_id,
                    allow_patterns=patterns,
                    local_files_only=not allow_download,
                    cache_dir=cache_dir,
                )
            )
        except Exception as err:  # LocalEntryNotFoundError, offline errors, bad ids
            cache = cache_dir or _hub_cache()
            tried.append(f"Hugging Face cache {cache} for {repo_id} ({type(err).__name__})")
        else:
            found = root / subfolder if subfolder else root
            if found.is_dir() and any(found.iterdir()):
                return found
            tried.append(f"Hugging Face cache {found} (empty or missing)")

    hint = (
        f"download it with {flag}, or pass a local folder"
        if not allow_download
        else "check the id and your network, or pass a local folder"
    )
    where = f" (subfolder {subfolder!r})" if subfolder else ""
    raise CheckpointNotFoundError(
        f"{what} {str(source)!r}{where} not found. Tried: " + "; ".join(tried) + f". Hub id: "
        f"{repo_id if looks_like_hub_id else 'none (not of the form owner/name)'}; {hint}."
    )
