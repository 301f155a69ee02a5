"""Segmentation half: DINOv2 decoder for affordance maps and surface normals, grasp packets."""
