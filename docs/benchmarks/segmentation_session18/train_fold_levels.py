"""session 16's train_fold.py with a U-Net of LEVELS poolings (the package's has 3) and inputs padded to a
multiple of 2**LEVELS.

    python train_fold_levels.py LEVELS FOLD SETTINGS_JSON TRAIN_JSON OUT [SEED]

With LEVELS 3 the network is the package's, weight for weight (the same modules built in the same order).
"""
import functools, runpy, sys
from pathlib import Path
import numpy as np
import cellmap.training_cnn as tc
import cellmap.segmentation_flows as sf

levels = int(sys.argv[1])
multiple = 2 ** levels


def build_unet(torch, base: int, maps: int = 2):
    nn = torch.nn

    def block(c_in, c_out):
        return nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1, bias=False), nn.BatchNorm2d(c_out),
                             nn.ReLU(inplace=True), nn.Conv2d(c_out, c_out, 3, padding=1, bias=False),
                             nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))

    class UNet(nn.Module):
        def __init__(self):
            super().__init__()
            widths = [base * 2 ** k for k in range(levels + 1)]
            self.down = nn.ModuleList([block(1, widths[0])] + [block(widths[k - 1], widths[k])
                                                               for k in range(1, levels)])
            self.bottom = block(widths[levels - 1], widths[levels])
            order = list(reversed(range(levels)))
            self.up = nn.ModuleList([nn.Conv2d(widths[k + 1], widths[k], 1) for k in order])
            self.merge = nn.ModuleList([block(2 * widths[k], widths[k]) for k in order])
            self.pool = nn.MaxPool2d(2)
            self.upsample = nn.Upsample(scale_factor=2, mode="nearest")
            self.head = nn.Conv2d(widths[0], maps, 1)

        def forward(self, x):
            skips = []
            for down in self.down:
                x = down(x)
                skips.append(x)
                x = self.pool(x)
            x = self.bottom(x)
            for up, merge, skip in zip(self.up, self.merge, reversed(skips)):
                x = merge(torch.cat([up(self.upsample(x)), skip], dim=1))
            return self.head(x)

    return UNet()


def run_flow_network(model, x):
    rows, cols = x.shape
    pad_r, pad_c = (-rows) % multiple, (-cols) % multiple
    padded = np.pad(x, ((0, pad_r), (0, pad_c)), mode="reflect") if (pad_r or pad_c) else x
    net = model.net
    net.setInput(np.ascontiguousarray(padded[None, None], dtype=np.float32))
    out = np.asarray(net.forward(), np.float32)[0, :, :rows, :cols]
    return np.stack([1.0 / (1.0 + np.exp(-out[0])), out[1] / sf.FLOW_SCALE, out[2] / sf.FLOW_SCALE])


tc._build_unet = build_unet
tc.export_onnx = functools.partial(tc.export_onnx, size_multiple=multiple)
sf.run_flow_network = run_flow_network
sys.argv = ["train_fold.py"] + sys.argv[2:]
runpy.run_path(str(Path(__file__).parents[1] / "segmentation_session16" / "train_fold.py"), run_name="__main__")
