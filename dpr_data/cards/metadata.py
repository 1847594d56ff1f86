"""The card's YAML front matter (a DatasetCardData): licence and gating, categories, configs, dataset_info.

ScanNet's Terms of Use forbid redistributing the data, so a ScanNet-derived card says `license: other`,
names the terms and asks for the signed terms before access (a gated, not-for-redistribution dataset).
ManiSkill demos follow ManiSkill's Apache-2.0 licence; the task assets keep their own licences (see the card).
"""

from __future__ import annotations

from huggingface_hub import DatasetCardData

from ..errors import CardError
from ..shards.manifest import Manifest
from .describe import DEMOS_KIND, SCANNET_KIND, Feature, split_table
from .hub_values import size_category

SCANNET_TERMS = {
    "license": "other",
    "license_name": "scannet-terms-of-use",
    "license_link": "http://kaldir.vc.in.tum.de/scannet/ScanNet_TOS.pdf",
    "extra_gated_prompt": (
        "These shards are derived from ScanNet. ScanNet's Terms of Use forbid redistributing its data: request "
        "access only if you have signed the ScanNet Terms of Use (http://kaldir.vc.in.tum.de/scannet/ScanNet_TOS.pdf) "
        "and keep these files to yourself. Not for redistribution."),
    "extra_gated_fields": {
        "I have signed the ScanNet Terms of Use and will not redistribute this data": "checkbox",
        "Affiliation": "text",
    },
}
MANISKILL_LICENSE = {"license": "apache-2.0"}

KIND_METADATA = {
    SCANNET_KIND: {
        **SCANNET_TERMS,
        "task_categories": ["image-feature-extraction", "depth-estimation"],
        "tags": ["webdataset", "rgb-d", "scannet", "self-supervised-learning", "dpr"],
        "source_datasets": ["extended|scannet"],
        "annotations_creators": ["no-annotation"],
    },
    DEMOS_KIND: {
        **MANISKILL_LICENSE,
        "task_categories": ["robotics", "reinforcement-learning"],
        "tags": ["webdataset", "maniskill", "behavior-cloning", "imitation-learning", "dpr"],
        "source_datasets": ["original"],
        "annotations_creators": ["machine-generated"],
    },
}


def _pretty_name(m: Manifest) -> str:
    extra = m.model_extra or {}
    if m.kind == DEMOS_KIND:
        return f"{extra.get('task')} demonstrations (dpr)"
    return "ScanNet RGB-D frames (dpr)"


def card_data(m: Manifest, features: list[Feature], pretty_name: str | None = None) -> DatasetCardData:
    """The front matter of a build's card. Split counts and bytes are the manifest's; `configs` point each
    split at its shard pattern, so the Hub's webdataset loader reads the tars as they are."""
    if m.kind not in KIND_METADATA:
        raise CardError(f"manifest kind {m.kind!r}: no card for this kind (known: {', '.join(KIND_METADATA)})")
    splits = split_table(m)
    if not splits:
        raise CardError("the build holds no samples: nothing to describe")
    total_bytes = sum(s["num_bytes"] for s in splits)
    extra = {}
    if m.kind == DEMOS_KIND:
        tags = KIND_METADATA[m.kind]["tags"]
        if not (m.model_extra or {}).get("cameras"):  # a state-only build: for RL experts, not behaviour cloning
            tags = [t for t in tags if t != "behavior-cloning"]
        extra["tags"] = [*tags, (m.model_extra or {}).get("task")]
    return DatasetCardData(
        pretty_name=pretty_name or _pretty_name(m),
        size_categories=[size_category(sum(s["num_examples"] for s in splits))],
        **{**KIND_METADATA[m.kind], **extra},
        configs=[{"config_name": "default",
                  "data_files": [{"split": s["name"], "path": s["patterns"] if len(s["patterns"]) > 1
                                  else s["patterns"][0]} for s in splits]}],
        dataset_info={
            "features": [f.hub for f in features],
            "splits": [{"name": s["name"], "num_bytes": s["num_bytes"], "num_examples": s["num_examples"]}
                       for s in splits],
            "download_size": total_bytes,
            "dataset_size": total_bytes,
        },
    )
