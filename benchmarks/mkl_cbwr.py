"""What MKL's conditional numerical reproducibility mode costs: one float32 update (forward,
backward, Adam) of a 23-256-256-1 MLP at batch 256, one torch thread, under whatever ``MKL_CBWR``
the process was started with. helmsman does not set it: the inexact TRPO resume it would also have
hidden had its cause in unaligned parameter views, fixed there (benchmarks/RESULTS.md, "Exact
resume and MKL's alignment").

    for m in unset AUTO,STRICT unset AUTO,STRICT; do
      if [ $m = unset ]; then env -u MKL_CBWR python -m benchmarks.mkl_cbwr; else MKL_CBWR=$m python -m benchmarks.mkl_cbwr; fi
    done
"""

from __future__ import annotations

import os
import time

import torch


def main() -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(23, 256), torch.nn.ReLU(), torch.nn.Linear(256, 256), torch.nn.ReLU(),
                              torch.nn.Linear(256, 1))
    opt = torch.optim.Adam(net.parameters(), 3e-4)
    x = torch.randn(256, 23)

    def step() -> None:
        loss = net(x).square().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()

    for _ in range(200):
        step()
    times = []
    for _ in range(5):
        t = time.perf_counter()
        for _ in range(500):
            step()
        times.append((time.perf_counter() - t) / 500 * 1e6)
    print(f"MKL_CBWR={os.environ.get('MKL_CBWR', 'unset')}: MLP 23-256-256-1, batch 256, forward + backward + Adam: "
          f"best {min(times):.0f} us, median {sorted(times)[2]:.0f} us")


if __name__ == "__main__":
    main()
