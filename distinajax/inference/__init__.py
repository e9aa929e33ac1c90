"""Inference: network outputs -> detections in image pixels (the program, its postprocess,
the detection records and drawing), shared by evaluate.py, predict.py and the export."""
