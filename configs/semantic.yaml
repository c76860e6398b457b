# Semantic + motion masking with the YOLO-FastestV2 COCO detector (issue 5).
#
#   dynslam run SEQ --out runs/x --config configs/semantic.yaml
#
# detection.model: relative paths are resolved against the CURRENT WORKING DIRECTORY (the config
# loader does not remember where this file lives), and ~ and $VARIABLES are expanded. The path
# below works when dynslam runs from the repository root with the shared data beside the checkout
# (../shared/data). From elsewhere, point it at the model explicitly, e.g.
#   --set detection.model=$DYNSLAM_SHARED_DATA/models/yolo_fastestv2_onnx/yolo-fastestv2_352.onnx
# The model is not shipped in the repository (its license is not stated; see
# ../shared/data/models/SOURCE.md). Class names come from coco.names beside the model.
detection:
  model: ../shared/data/models/yolo_fastestv2_onnx/yolo-fastestv2_352.onnx
  format: fastestv2
  dynamic_classes: [person]
masking:
  mode: semantic+motion
