"""The reference on-device KS-APR pipeline: onnxruntime + OpenCV + numpy only (never torch).

Stages, in the phone's order: decode → APR → pose-based retrieval (:mod:`.retrieval`) → SIFT on the
query and the retrieved image → kNN matching + ratio test → keyframe decision.
"""
