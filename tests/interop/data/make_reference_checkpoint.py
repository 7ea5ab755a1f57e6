"""Writes reference_style_checkpoint.pt beside this file with torch.save, in the layout of the
reference's main.py with save_full: {'net', 'args', 'optimizer', 'scheduler', 'amp'}.

The tensors are small stand-ins with known values (tests/interop/test_torch_checkpoint.py
rebuilds them with numpy), so the file is a few kB; `net` holds a DataParallel prefix, an int64
counter, a float16 tensor, a bfloat16 tensor and a strided view into a shared storage.
Regenerate with `python tests/interop/data/make_reference_checkpoint.py` (needs torch).
"""

import argparse
import collections
import os

import torch

HERE = os.path.dirname(os.path.abspath(__file__))


def build() -> dict:
    torch.manual_seed(0)
    conv = torch.nn.Conv2d(3, 4, 3)
    with torch.no_grad():
        conv.weight.copy_(torch.arange(4 * 3 * 3 * 3, dtype=torch.float32).reshape(4, 3, 3, 3) / 100)
        conv.bias.copy_(torch.tensor([0.5, -0.5, 1.5, -1.5]))
    base = torch.arange(24, dtype=torch.float32).reshape(4, 6)
    net = collections.OrderedDict()
    net["module.encoder.conv.weight"] = conv.weight.detach().clone()  # before the step
    net["module.encoder.conv.bias"] = conv.bias.detach().clone()
    net["module.encoder.bn.running_mean"] = torch.zeros(4)
    net["module.encoder.bn.num_batches_tracked"] = torch.tensor(80, dtype=torch.int64)
    net["module.decoder.half"] = torch.arange(6, dtype=torch.float16) / 4
    net["module.decoder.bf16"] = torch.arange(6, dtype=torch.bfloat16) / 4
    net["module.decoder.base"] = base
    net["module.decoder.view"] = base[1:, ::2]  # offset 6, strides (6, 2), shares base's storage
    args = argparse.Namespace(lr=1.5e-4, epochs=80, batch_size=12, milestones=[28, 36, 48, 60, 72],
                              betas=(0.9, 0.999), save_full=True, dataset="LASER-ToF", amp_level="O0")
    optimizer = torch.optim.AdamW(conv.parameters(), lr=args.lr, betas=args.betas, weight_decay=0.01)
    conv(torch.ones(1, 3, 5, 5)).sum().backward()
    optimizer.step()
    scheduler = torch.optim.lr_scheduler.MultiStepLR(optimizer, milestones=args.milestones, gamma=0.5)
    amp = collections.OrderedDict(loss_scaler0={"loss_scale": 65536.0, "unskipped": 0})
    return {"net": net, "args": args, "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
            "amp": amp}


if __name__ == "__main__":
    torch.save(build(), os.path.join(HERE, "reference_style_checkpoint.pt"))
    print(torch.__version__)
