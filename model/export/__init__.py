"""Exported plan runtimes (ONNX Runtime, OpenVINO) beside eager PyTorch and TorchScript.

``stages``: the plan path's networks as exportable modules; ``onnx`` / ``openvino``: export and
inference; ``manifest``: export directories and the staleness rule; ``parity``: the comparison with
eager PyTorch; ``runtimes``: building, attaching and choosing a runtime; ``cli``: ``worlddrive export``.
"""
