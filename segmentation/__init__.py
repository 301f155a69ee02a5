"""Segmentation half: where to act on an object, and from which direction.

A decoder over frozen DINOv2 predicts 7 affordance maps and a surface-normal field; a grasp
packet turns them into a point and a normal per task. The main verbs are importable from the
package itself (loaded on first use, so ``import segmentation`` stays light)::

    import segmentation as seg

    run_dir = seg.train(seg.TrainConfig(data="data/umd", out="runs/seed42"))
    result = seg.evaluate_checkpoint(run_dir, "data/umd")
    packets = seg.predict_file(run_dir, "mug.jpg", depth="mug_depth.png").packets
    seg.write_report({"ours": [result]}, "reports/seg")
    seg.run_protocol(seg.ProtocolConfig(data="data/umd", out="runs/paper"))  # all of the above

Example:
    >>> import segmentation
    >>> model, config = segmentation.load_run(seg_run)
    >>> segmentation.grasp_packet
    <function grasp_packet at ...>
"""

from __future__ import annotations

from affprobe.lazy import lazy_exports

#: Public name -> the module that defines it.
_EXPORTS: dict[str, str] = {
    **dict.fromkeys(
        ("TrainConfig", "DataConfig", "ModelConfig", "AugmentConfig", "EvalConfig",
         "PredictConfig", "IsolationConfig", "ReportConfig", "NormalsConfig", "AuditConfig"),
        "segmentation.config",
    ),
    "train": "segmentation.trainer",
    "resume_config": "segmentation.run_config",
    "load_run": "segmentation.checkpoint",
    "UMDSegmentationDataset": "segmentation.data",
    "build_model": "segmentation.model",
    "normals_from_depth": "segmentation.normals",
    "write_normals": "segmentation.normals_writer",
    **dict.fromkeys(("evaluate_checkpoint", "evaluate_folders", "EvalResult"),
                    "segmentation.evaluate"),
    **dict.fromkeys(("grasp_packet", "grasp_packets", "GraspPacket", "default_camera"),
                    "segmentation.grasp"),
    **dict.fromkeys(("predict_file", "predict_images", "iter_predictions", "predict_maps",
                     "PredictionRun"), "segmentation.predict"),
    "render_overlay": "segmentation.overlay",
    **dict.fromkeys(("load_isolator", "Isolator", "Isolation"), "segmentation.isolation"),
    **dict.fromkeys(("plot_contact_sheet", "sheet_row"), "segmentation.contact_sheet"),
    **dict.fromkeys(("write_report", "load_groups"), "segmentation.report"),
    "ProtocolConfig": "segmentation.plan",
    **dict.fromkeys(("run_protocol", "demo", "demo_run"), "segmentation.protocol"),
    **dict.fromkeys(("plot_curves", "plot_per_class", "plot_examples"), "segmentation.plots"),
}

__all__ = sorted(_EXPORTS)

__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
