"""Neural networks: `pointnet2` (PointNet++ segmentation backbone)."""
