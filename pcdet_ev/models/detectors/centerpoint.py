"""The stage-1 (active-time) detector: an RPN chain, CenterHead and an optional RoI head."""

from __future__ import annotations

from typing import Any, Dict, List, Mapping, Tuple

from ...registry import DETECTOR
from .detector3d_template import Detector3DTemplate

__all__ = ["CenterPoint"]


@DETECTOR.register
# OpenPCDet's names of the same wiring: the dense-head-plus-RoI-head detector (VoxelRCNN) and
# the anchor-head ones (SECONDNet, PointPillar)
@DETECTOR.register(name="VoxelRCNN")
@DETECTOR.register(name="SECONDNet")
@DETECTOR.register(name="PointPillar")
class CenterPoint(Detector3DTemplate):
    """VFE -> 3D backbone / pillar scatter -> BEV backbone -> (image backbone) -> dense head
    (CenterHead or AnchorHeadSingle) -> (RoI head), as configured.

    Training: forward returns ({'loss'}, tb_dict, disp_dict), the dense head's loss plus the RoI
    head's when there is one. Eval: (pred_dicts, recall_dict), pred_dicts a list of B dicts
    {pred_boxes (K, 7), pred_scores (K,), pred_labels (K,) 1-based} (OpenPCDet's format).
    """

    # the batch_dict keys the detector itself reads (its modules declare their own; the
    # post-processing reads the head outputs and gt_boxes for the recall)
    BATCH_READS = (
        "batch_size",
        "final_box_dicts",
        "rois",
        "roi_scores",
        "roi_labels",
        "batch_box_preds",
        "batch_cls_preds",
        "cls_preds_normalized",
        "gt_boxes",
    )
    BATCH_WRITES = ()

    def __init__(self, model_cfg: Mapping, num_class: int, dataset: Any) -> None:
        super().__init__(model_cfg=model_cfg, num_class=num_class, dataset=dataset)
        self.module_list = self.build_networks()

    def forward(self, batch_dict: Dict[str, Any]) -> Tuple[Any, ...]:
        for module in self.module_list:
            batch_dict = module(batch_dict)
        if self.training:
            loss, tb_dict, disp_dict = self.get_training_loss()
            return {"loss": loss}, tb_dict, disp_dict
        pred_dicts, recall_dict = self.post_processing(batch_dict)
        return pred_dicts, recall_dict

    def get_training_loss(self) -> Tuple[Any, Dict[str, float], Dict[str, Any]]:
        loss, tb_dict = self.dense_head.get_loss()
        if self.roi_head is not None:
            loss_rcnn, tb_dict = self.roi_head.get_loss(tb_dict)
            loss = loss + loss_rcnn
        return loss, tb_dict, {}

    def infer(self, batch_dict: Dict[str, Any]) -> List[dict]:
        """Eval-mode predictions of a collated batch already on the model's device."""
        pred_dicts, _ = self.forward(batch_dict)
        return pred_dicts
