"""Real architectures exported with torch.onnx, beside the hand-built stand-ins.

The hand-built graphs of onnx_builders.py do exactly what a test tells them;
real exports have pitfalls the stand-ins do not, e.g. the Hugging Face
Depth-Anything head interpolates to a size that tracing freezes, so an export
declared with dynamic height and width returns maps of the example input's
size whatever the input (518 x 518 for the usual export). These builders need
torch and transformers (the ``dev`` extra); callers skip without them.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["EXAMPLE_SIZE", "export_depth_anything"]

#: (h, w) of the example input the export is traced with: the frozen output size.
EXAMPLE_SIZE = (70, 98)


def export_depth_anything(path: str | Path, input_name: str, output_name: str) -> Path:
    """Depth-Anything V2 (transformers' ``DepthAnythingForDepthEstimation``), tiny, random weights.

    A 4-layer DINOv2 backbone of width 32 and a DPT head of width 16, seeded,
    exported with dynamic batch, height and width to ``path`` with the given
    I/O names (``image``/``depth`` as fabio-sim's exports, ``pixel_values``/
    ``predicted_depth`` as Hugging Face's).
    """
    import warnings

    import torch
    from transformers import DepthAnythingConfig, DepthAnythingForDepthEstimation, Dinov2Config

    backbone = Dinov2Config(
        hidden_size=32,
        num_hidden_layers=4,
        num_attention_heads=2,
        intermediate_size=64,
        patch_size=14,
        image_size=518,
        out_features=["stage1", "stage2", "stage3", "stage4"],
        reshape_hidden_states=False,
    )
    config = DepthAnythingConfig(
        backbone_config=backbone,
        reassemble_hidden_size=32,
        neck_hidden_sizes=[16, 16, 16, 16],
        fusion_hidden_size=16,
        head_hidden_size=8,
        patch_size=14,
        depth_estimation_type="relative",
    )
    torch.manual_seed(0)
    model = DepthAnythingForDepthEstimation(config).eval()

    class Wrapped(torch.nn.Module):
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, x):
            return self.inner(pixel_values=x).predicted_depth

    example = torch.rand(1, 3, *EXAMPLE_SIZE)
    path = Path(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tracer warnings about the frozen sizes
        torch.onnx.export(
            Wrapped(model),
            (example,),
            str(path),
            input_names=[input_name],
            output_names=[output_name],
            dynamic_axes={
                input_name: {0: "batch", 2: "height", 3: "width"},
                output_name: {0: "batch", 1: "height", 2: "width"},
            },
            opset_version=17,
            dynamo=False,
        )
    return path
