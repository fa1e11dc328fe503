"""The BCI demo's three commands on the `tokensteer` app (one per terminal, or `bci-demo --spawn`)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer


def register(app: typer.Typer) -> None:
    """Add `bci-neural`, `bci-decoder` and `bci-demo` to `app`."""

    @app.command("bci-neural")
    def bci_neural(
        rate: Annotated[float, typer.Option(help="Samples per second of the neural stream (50-1,000).")] = 250.0,
        calibration_s: Annotated[float, typer.Option(help="Length of the calibration block (s).")] = 30.0,
        seed: Annotated[int, typer.Option(help="Population and user seed.")] = 0,
        duration_s: Annotated[float, typer.Option(help="Stop after this long (s).")] = 3600.0,
    ) -> None:
        """A synthetic neural LSL outlet (cosine-tuned Poisson units) and the simulated user behind it."""
        from tokensteer_plugin_lsl import loopback

        from .neural import NeuralOptions, run
        from .streams import SESSION

        loopback.configure(SESSION)
        run(NeuralOptions(rate_hz=rate, calibration_s=calibration_s, seed=seed, duration_s=duration_s),
            report=lambda line: typer.echo(f"[bci-neural] {line}"))

    @app.command("bci-decoder")
    def bci_decoder(
        timeout_s: Annotated[float, typer.Option(help="How long to wait for the neural stream (s).")] = 120.0,
        duration_s: Annotated[float, typer.Option(help="Stop after this long (s).")] = 3600.0,
    ) -> None:
        """Fit a Kalman decoder on the calibration block, then publish the decoded velocity over LSL."""
        from tokensteer_plugin_lsl import loopback

        from .decoder import DecoderError, DecoderOptions, run
        from .streams import SESSION

        loopback.configure(SESSION)
        try:
            run(DecoderOptions(resolve_timeout_s=timeout_s, duration_s=duration_s),
                report=lambda line: typer.echo(f"[bci-decoder] {line}"))
        except DecoderError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None

    @app.command("bci-demo")
    def bci_demo(
        heading: Annotated[float, typer.Option(help="Where the user reaches: degrees from forward toward left.")] = 20.0,
        reach_s: Annotated[float, typer.Option(help="How long the user reaches at each episode's start (s).")] = 1.5,
        episodes: Annotated[int, typer.Option(help="Episodes to run.")] = 1,
        seed: Annotated[int, typer.Option(help="First scene seed.")] = 0,
        magnitude: Annotated[float, typer.Option(help="Steering speed (m/s) at the decoder's full speed.")] = 1.0,
        window_width: Annotated[int, typer.Option(help="Injection window w (tokens).")] = 2,
        max_steps: Annotated[int, typer.Option(help="Episode limit in 15 Hz steps.")] = 600,
        out: Annotated[Path, typer.Option(help="Where summary.json goes.")] = Path("runs/bci-demo"),
        spawn: Annotated[bool, typer.Option(help="Also start bci-neural and bci-decoder here (one command).")] = False,
        rate: Annotated[float, typer.Option(help="With --spawn: the neural stream's rate (Hz).")] = 250.0,
        calibration_s: Annotated[float, typer.Option(help="With --spawn: the calibration block (s).")] = 30.0,
        tiny: Annotated[bool, typer.Option(help="Serve the tiny random policy (tests: fast start, meaningless motion).")] = False,
        policy: Annotated[Optional[Path], typer.Option(help="Policy directory to serve (default: the embedded policy).")] = None,
    ) -> None:
        """Steer episodes from a decoder in the loop: the services read the decoder's LSL velocity stream."""
        from ..cli import _policy_setup
        from ..client import PolicySetup
        from .demo import BciDemoOptions, run_bci_demo

        setup = PolicySetup(tiny=True) if tiny else _policy_setup(policy)
        options = BciDemoOptions(heading_deg=heading, reach_s=reach_s, episodes=episodes, seed=seed, magnitude=magnitude,
                                 window_width=window_width, max_steps=max_steps, out_dir=out, spawn=spawn, rate_hz=rate,
                                 calibration_s=calibration_s, policy=setup)
        summary = run_bci_demo(options, report=lambda line: typer.echo(f"[bci-demo] {line}"))
        typer.echo(json.dumps(summary, indent=2))
