"""The `tokensteer` command for the person at the keyboard."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
import uuid
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Optional

import typer

from tokensteer_proto.runtime import on_stop_signals

from .launcher import Launcher, LaunchError, RunState, state_dir
from .status import collect_status, format_status

if TYPE_CHECKING:
    from tokensteer_proto.settings import ZenohSettings

app = typer.Typer(add_completion=False, no_args_is_help=True, help="Token Steering: steer a pi0-FAST policy with your intent.")


def _policy_setup(policy: Optional[Path]):
    """The policy service's setup for `--policy DIR` (None: the deployment's default model)."""
    from tokensteer_policy.policy_dir import PolicyDir, PolicyDirError

    from .client import PolicySetup

    if policy is None:
        return PolicySetup()
    try:
        return PolicySetup(policy=PolicyDir(policy))
    except PolicyDirError as exc:
        raise typer.BadParameter(str(exc)) from None


def _state_file() -> Path:
    return state_dir() / "up.json"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@app.command()
def up(
    namespace: Annotated[Optional[str], typer.Option(help="Deployment namespace (default: a fresh one per run).")] = None,
    port: Annotated[int, typer.Option(help="Router port on 127.0.0.1 (0: any free port).")] = 0,
    only: Annotated[Optional[str], typer.Option(help="Comma-separated services to start (default: all).")] = None,
    timeout: Annotated[Optional[float], typer.Option(help="Seconds to wait for every service to be alive (default: $TOKENSTEER_STARTUP_TIMEOUT_S, else 300).")] = None,
    keyboard: Annotated[bool, typer.Option(help="Steer from this terminal: the intent service runs the keyboard plugin here.")] = False,
    secure: Annotated[bool, typer.Option(help="Secured profile: TLS, a login per service, deny-by-default ACL (docs/security.md).")] = False,
    policy: Annotated[Optional[Path], typer.Option(help="Policy directory to serve (checkpoint/, text_tokenizer/, fast_tokenizer/; e.g. one `tokensteer convert openpi` wrote); default: the embedded policy.")] = None,
    zenohd: Annotated[Optional[Path], typer.Option(help="Run this zenohd binary as the router instead of the Python one (same port rules, restarted the same way; not with --secure).")] = None,
    sims: Annotated[int, typer.Option(help="Robots: each its own sim, intent and kinematics (robot ids 0..N-1 in the keys), one policy for all, decoding them in batches.")] = 1,
) -> None:
    """Start every service as a local process and supervise them until Ctrl-C or `tokensteer down`."""
    from .client import DeploymentSettings, IntentSetup, service_definitions

    if secure and sims != 1:
        raise typer.BadParameter("the secured profile grants one robot's keys; run several robots without --secure")
    try:
        settings = DeploymentSettings(intent=IntentSetup(plugins=("keyboard",) if keyboard else None), policy=_policy_setup(policy),
                                      only=tuple(s.strip() for s in only.split(",") if s.strip()) if only else None, robots=sims)
        definitions = service_definitions(settings)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    if _state_file().exists() and _pid_alive(RunState.load(_state_file()).launcher_pid):
        typer.echo(f"a deployment is already up (state in {_state_file()}); run `tokensteer down` first", err=True)
        raise typer.Exit(2)
    stop = threading.Event()
    on_stop_signals(stop.set)
    report = lambda line: typer.echo(f"[tokensteer] {line}")  # noqa: E731
    namespace = namespace or f"ts-{uuid.uuid4().hex[:8]}"
    profile = None
    if secure:
        from tokensteer_proto.keys import Keys

        from .secure import write_profile

        profile = write_profile(state_dir() / "secure" / namespace, Keys(namespace))
        report(f"secured: TLS, usrpwd logins and a deny-by-default ACL in {profile.directory}")
    launcher = Launcher(definitions, namespace=namespace, router_listen=f"{'tls' if secure else 'tcp'}/127.0.0.1:{port}",
                        startup_timeout_s=timeout, report=report, interactive=frozenset({"intent"} if keyboard else ()),
                        state_file=_state_file(), secure=profile, zenohd=zenohd)
    code = 0
    try:
        launcher.start()
        report("up; Ctrl-C or `tokensteer down` stops everything")
        launcher.supervise(stop)
    except LaunchError as exc:
        report(f"launch failed: {exc}")
        code = 1
    finally:
        codes = launcher.stop()
        _state_file().unlink(missing_ok=True)
        if profile is not None:  # its passwords and keys served this deployment only
            import shutil

            shutil.rmtree(profile.directory, ignore_errors=True)
        report("down: " + ", ".join(f"{n}={c}" for n, c in codes.items()))
    raise typer.Exit(code)


@app.command()
def down(timeout: Annotated[float, typer.Option(help="Seconds to wait for a clean stop.")] = 20.0) -> None:
    """Stop the deployment started by `tokensteer up`; nothing is left running."""
    if not _state_file().exists():
        typer.echo("nothing is up")
        return
    state = RunState.load(_state_file())
    if _pid_alive(state.launcher_pid):
        os.kill(state.launcher_pid, signal.SIGTERM)
        deadline = time.monotonic() + timeout
        while _pid_alive(state.launcher_pid) and time.monotonic() < deadline:
            time.sleep(0.1)
    leftovers = [n for n, pid in state.pids.items() if _pid_alive(pid)]
    for name in leftovers:
        os.kill(state.pids[name], signal.SIGKILL)
        typer.echo(f"{name}: still running after the launcher stopped, killed")
    _state_file().unlink(missing_ok=True)
    typer.echo(f"down (namespace {state.namespace})")


@app.command()
def restart(
    service: Annotated[str, typer.Argument(help="Service to restart (kinematics, intent, policy, sim) or `router`.")],
    timeout: Annotated[Optional[float], typer.Option(help="Seconds to wait until it is alive again (default: the start deadline, $TOKENSTEER_STARTUP_TIMEOUT_S or 300, plus 30).")] = None,
) -> None:
    """Restart one service (or the router) of the deployment `tokensteer up` runs; the others keep running."""
    import zenoh

    from tokensteer_proto import codec
    from tokensteer_proto.keys import Keys
    from tokensteer_proto.messages import LauncherCommand, LauncherEvent

    if not _state_file().exists():
        typer.echo("nothing is up", err=True)
        raise typer.Exit(1)
    state = RunState.load(_state_file())
    if timeout is None:  # the launcher's own start deadline ends a restart that hangs; answer after it
        from tokensteer_proto.settings import startup_timeout_s

        timeout = startup_timeout_s() + 30
    command = LauncherCommand.now("cli", 1, action="restart", service=service)
    with zenoh.open(state.zenoh_settings().to_config()) as session:
        replies = list(session.get(Keys(state.namespace).launcher, payload=codec.encode(command), timeout=timeout))
    if not replies:
        typer.echo(f"no answer from the launcher within {timeout:.0f} s", err=True)
        raise typer.Exit(1)
    if replies[0].err is not None:
        typer.echo(replies[0].err.payload.to_string(), err=True)
        raise typer.Exit(1)
    event = codec.decode(replies[0].ok.payload.to_bytes(), LauncherEvent)
    typer.echo(f"{event.service}: restarted, pid {event.pid}, alive in {event.seconds:.1f} s")


@app.command()
def status(
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON rows.")] = False,
    connect: Annotated[Optional[str], typer.Option(help="Router endpoint (default: the one `up` started).")] = None,
    namespace: Annotated[Optional[str], typer.Option(help="Namespace (default: the one `up` started).")] = None,
) -> None:
    """List live services with their heartbeat counters (in, out, rejected, ...)."""
    connect, namespace, settings = _deployment(connect, namespace)
    rows = collect_status([connect], namespace, settings=settings)
    typer.echo(json.dumps(rows) if as_json else format_status(rows))


def _deployment(connect: Optional[str], namespace: Optional[str]) -> tuple[str, str, Optional[ZenohSettings]]:
    """Router endpoint, namespace and Zenoh settings (the secured login and TLS of `up --secure`):
    as given, else those of the deployment `up` started (settings None: a plain client)."""
    settings = None
    if connect is None or namespace is None:
        if not _state_file().exists():
            typer.echo("nothing is up (or pass --connect and --namespace)", err=True)
            raise typer.Exit(1)
        state = RunState.load(_state_file())
        connect, namespace = connect or state.router[0], namespace or state.namespace
        settings = state.zenoh_settings().model_copy(update={"connect": [connect]})
    return connect, namespace, settings


@app.command()
def steer(
    task: Annotated[str, typer.Option(help="Task to steer (block_bowl, language_blocks, scattered_blocks, drawer, sponge_swap).")] = "block_bowl",
    seed: Annotated[int, typer.Option(help="Seed of the first episode (`n` moves to the next).")] = 0,
    magnitude: Annotated[float, typer.Option(help="Steering speed of a key press (m/s; the paper's user study: 0.5).")] = 0.5,
    window_width: Annotated[int, typer.Option(help="Injection window w (tokens; the user study: 4).")] = 4,
    window_start: Annotated[int, typer.Option(help="Injection start b.")] = 0,
    max_steps: Annotated[int, typer.Option(help="Episode timeout in 15 Hz steps.")] = 600,
    interrupt: Annotated[bool, typer.Option(help="A key press drops the rest of the open-loop chunk and acts at once.")] = True,
    viewer: Annotated[str, typer.Option(help="auto (a window with a display, else the web viewer), native, web or none.")] = "auto",
    grpc_port: Annotated[int, typer.Option(help="Port of rerun's gRPC proxy.")] = 9876,
    web_port: Annotated[int, typer.Option(help="Port of the web viewer.")] = 9090,
    out: Annotated[Path, typer.Option(help="Where the session summary and each episode's .rrd go.")] = Path("runs/steer"),
    timeout: Annotated[Optional[float], typer.Option(help="Seconds to wait for every service to be alive (default: $TOKENSTEER_STARTUP_TIMEOUT_S, else 300).")] = None,
) -> None:
    """Steer it yourself: services up, the live view, an episode started, this terminal as the keyboard."""
    from .steer import SteerOptions, format_summary, run_steer

    if _state_file().exists() and _pid_alive(RunState.load(_state_file()).launcher_pid):
        typer.echo(f"a deployment is already up (state in {_state_file()}); run `tokensteer down` first", err=True)
        raise typer.Exit(2)
    stop = threading.Event()
    on_stop_signals(stop.set)
    options = SteerOptions(task=task, seed=seed, magnitude=magnitude, window_width=window_width, window_start=window_start,
                           max_steps=max_steps, interrupt=interrupt, viewer=viewer, grpc_port=grpc_port, web_port=web_port,
                           out_dir=out, startup_timeout_s=timeout)
    try:
        summary = run_steer(options, stop)
    except (LaunchError, RuntimeError) as exc:  # a service that did not come up, a sim that refused to start
        typer.echo(f"[steer] stopped: {exc}", err=True)
        raise typer.Exit(1)
    typer.echo(format_summary(summary))
    typer.echo(f"(summary in {out / 'session.json'}, episodes as .rrd in {out / 'rrd'}: replay with `rerun FILE`)")


@app.command()
def view(
    connect: Annotated[Optional[str], typer.Option(help="Router endpoint (default: the one `up` started).")] = None,
    namespace: Annotated[Optional[str], typer.Option(help="Namespace (default: the one `up` started).")] = None,
    viewer: Annotated[str, typer.Option(help="native, web (a URL to open in a browser; for SSH), none, or auto: native where there is a display.")] = "auto",
    viewer_url: Annotated[Optional[str], typer.Option(help="Send to a rerun viewer that is already running (rerun+http://host:port/proxy).")] = None,
    save_dir: Annotated[Optional[Path], typer.Option(help="Save each episode as <dir>/<episode_id>.rrd (replay: `rerun FILE`).")] = None,
    bind: Annotated[str, typer.Option(help="Address the web viewer listens on.")] = "127.0.0.1",
    grpc_port: Annotated[int, typer.Option(help="Port of rerun's gRPC proxy.")] = 9876,
    web_port: Annotated[int, typer.Option(help="Port of the web viewer page.")] = 9090,
) -> None:
    """Join a deployment over Zenoh and show it live in rerun: cameras, scene, intent, tokens, events."""
    from tokensteer_proto.settings import ZenohSettings
    from tokensteer_view.service import ViewService
    from tokensteer_view.settings import ViewSettings

    connect, namespace, zenoh_settings = _deployment(connect, namespace)
    zenoh_settings = zenoh_settings or ZenohSettings(mode="client", connect=[connect])
    settings = ViewSettings(namespace=namespace, instance=f"view-{os.getpid()}", zenoh=zenoh_settings,
                            viewer=viewer, viewer_url=viewer_url, save_dir=save_dir, bind=bind, grpc_port=grpc_port, web_port=web_port)
    raise typer.Exit(ViewService(settings).run())


@app.command("secure-init")
def secure_init(
    directory: Annotated[Path, typer.Argument(help="Where to write the profile (must not exist).")] = Path("secure"),
    namespace: Annotated[str, typer.Option(help="Deployment namespace the ACL is written for.")] = "default",
    host: Annotated[Optional[list[str]], typer.Option(help="Extra name or IP the router's certificate is valid for (repeatable).")] = None,
) -> None:
    """Write a secured profile for compose (compose.secure.yaml): logins, ACL, CA and router certificate."""
    from tokensteer_proto.keys import Keys

    from .secure import write_profile

    if directory.exists():
        typer.echo(f"{directory} exists; remove it or choose another directory", err=True)
        raise typer.Exit(2)
    profile = write_profile(directory, Keys(namespace), host or [])
    typer.echo(f"wrote {', '.join(sorted(p.name for p in profile.directory.iterdir()))} to {profile.directory}")


@app.command()
def router(listen: Annotated[str, typer.Option(help="Endpoint to listen on.")] = "tcp/127.0.0.1:7447") -> None:
    """Run a Zenoh router (for multi-machine setups without the eclipse/zenoh image)."""
    from .router import run_router

    raise typer.Exit(run_router([listen]))


@app.command()
def collect(
    root: Annotated[Path, typer.Option(help="Collection directory: new, or an interrupted collection of the same settings to resume.")] = Path("runs/demos"),
    block_bowl: Annotated[int, typer.Option(help="Successful block_bowl episodes (expert picks a random block).")] = 250,
    language_blocks: Annotated[int, typer.Option(help="Successful language_blocks episodes.")] = 200,
    scattered_blocks: Annotated[int, typer.Option(help="Successful scattered_blocks episodes.")] = 50,
    drawer: Annotated[int, typer.Option(help="Successful drawer episodes (banana into the drawer, then close it).")] = 0,
    sponge_swap: Annotated[int, typer.Option(help="Successful sponge_swap episodes (three moves).")] = 0,
    image_size: Annotated[int, typer.Option(help="Square resolution of both cameras.")] = 64,
    workers: Annotated[int, typer.Option(help="Parallel sim processes.")] = 1,
    minutes: Annotated[Optional[float], typer.Option(help="Stop cleanly after this many minutes.")] = None,
    seed_base: Annotated[int, typer.Option(help="First demonstration seed (use a new base for an extra dataset).")] = 1_000_000,
    push_prob: Annotated[float, typer.Option(help="Fraction of bowl-task episodes that start with an approach push toward the expert's block.")] = 0.0,
    push_descent: Annotated[float, typer.Option(help="Largest descent speed of a push, as a fraction of its horizontal speed (drawn uniformly from 0..this; 0 keeps pushes level).")] = 0.0,
    swing_prob: Annotated[float, typer.Option(help="Share of the pushes toward a block left or right of the tool that turn the base joint alone (the arc a sideways w = 2 steering chunk makes).")] = 0.0,
    miss_prob: Annotated[float, typer.Option(help="Fraction of bowl-task episodes that record the recovery from a deliberately missed grasp (the miss itself is not recorded).")] = 0.0,
    steer_policy: Annotated[Optional[Path], typer.Option(help="Trained policy directory for steered lead-ins (DAgger): it drives first, steered toward the expert's block (w = 2, 1 m/s for 1 s), then free; the expert labels every step and drives the rest.")] = None,
    steer_prob: Annotated[float, typer.Option(help="Fraction of bowl-task episodes with a steered lead-in by --steer-policy.")] = 0.0,
    steer_free_s: Annotated[float, typer.Option(help="Longest the lead-in policy drives on, free, after its steered second (drawn uniformly from 0..this).")] = 2.0,
    shard_episodes: Annotated[int, typer.Option(help="Episodes per shard (one LeRobot dataset each; an interruption loses at most one).")] = 200,
) -> None:
    """Record scripted-expert demonstrations (perturbed, relabelled) as LeRobot datasets; the same command resumes an interrupted run."""
    from .training.collect import CollectConfig, collect as run_collect

    counts = {"block_bowl": block_bowl, "language_blocks": language_blocks, "scattered_blocks": scattered_blocks,
              "drawer": drawer, "sponge_swap": sponge_swap}
    cfg = CollectConfig(root=root, episodes={k: v for k, v in counts.items() if v > 0}, image_size=image_size,
                        workers=workers, time_budget_s=None if minutes is None else minutes * 60, seed_base=seed_base,
                        push_prob=push_prob, push_descent=(0.0, push_descent), swing_prob=swing_prob, miss_prob=miss_prob,
                        steer_policy=steer_policy, steer_prob=steer_prob, steer_free_s=(0.0, steer_free_s),
                        shard_episodes=shard_episodes)
    stop = threading.Event()
    on_stop_signals(stop.set)  # finalise the dataset with what was kept, instead of dying mid-write
    typer.echo(json.dumps(run_collect(cfg, report=typer.echo, stop=stop), indent=2))


@app.command()
def train(
    data: Annotated[str, typer.Option(help="Dataset directory written by `tokensteer collect` (several: comma-separated; `DIR:task+task` keeps only those tasks of DIR).")] = "runs/demos",
    out: Annotated[Path, typer.Option(help="Run directory; an existing one is resumed.")] = Path("runs/train"),
    seed: Annotated[int, typer.Option(help="Seed (weights, split, batches).")] = 0,
    tasks: Annotated[Optional[str], typer.Option(help="Comma-separated tasks to train on (default: every episode of the datasets).")] = None,
    steps: Annotated[int, typer.Option(help="Optimiser steps (the cosine schedule spans them).")] = 8000,
    batch_size: Annotated[int, typer.Option(help="Frames per step.")] = 32,
    lr: Annotated[float, typer.Option(help="Peak AdamW learning rate.")] = 1e-3,
    eval_every: Annotated[int, typer.Option(help="Steps between validation, checkpoint and loss plot.")] = 250,
    patience: Annotated[int, typer.Option(help="Early stopping: validations without improvement.")] = 10,
    fast_vocab: Annotated[int, typer.Option(help="FAST BPE vocabulary size.")] = 512,
    width: Annotated[int, typer.Option(help="Gemma width.")] = 128,
    depth: Annotated[int, typer.Option(help="Gemma layers (more than --init-from's: grown as identity layers).")] = 4,
    vision_depth: Annotated[int, typer.Option(help="SigLIP layers (more than --init-from's: grown as identity layers).")] = 2,
    mlp_dim: Annotated[int, typer.Option(help="Gemma MLP width.")] = 256,
    patch_size: Annotated[int, typer.Option(help="SigLIP patch size in pixels.")] = 16,
    shift: Annotated[int, typer.Option(help="Random image shift augmentation (pixels).")] = 3,
    threads: Annotated[int, typer.Option(help="torch CPU threads.")] = 1,
    device: Annotated[str, typer.Option(help="torch device to train on: cpu, or cuda on a GPU.")] = "cpu",
    minutes: Annotated[Optional[float], typer.Option(help="Stop (everything saved, resumable) after this many minutes.")] = None,
    init_from: Annotated[Optional[Path], typer.Option(help="Warm start from a trained policy directory (its weights, tokenizers, stats).")] = None,
    warmup: Annotated[int, typer.Option(help="Learning-rate warm-up steps.")] = 300,
) -> None:
    """Fit the FAST tokenizer and train the tiny pi0-FAST on the demonstrations (resumable)."""
    from .training.train import TrainConfig, train as run_train

    cfg = TrainConfig(data=data, out=out, seed=seed, tasks=tuple(t.strip() for t in tasks.split(",")) if tasks else None, steps=steps, batch_size=batch_size, lr=lr, eval_every=eval_every,
                      patience=patience, fast_vocab=fast_vocab, width=width, depth=depth, vision_depth=vision_depth,
                      mlp_dim=mlp_dim, patch_size=patch_size, shift=shift, threads=threads, device=device,
                      time_budget_s=None if minutes is None else minutes * 60, init_from=init_from, warmup=warmup)
    typer.echo(json.dumps(run_train(cfg, report=typer.echo), indent=2))


@app.command("eval")
def eval_(
    checkpoint: Annotated[Optional[Path], typer.Option(help="Trained policy directory (checkpoint/, text_tokenizer/, fast_tokenizer/); default: the embedded policy.")] = None,
    seeds: Annotated[int, typer.Option(help="Held-out seeds per task (language_blocks: split over its instructions).")] = 40,
    steer_seeds: Annotated[int, typer.Option(help="Steered block_bowl seeds per direction (0: none).")] = 20,
    steer_seed_base: Annotated[int, typer.Option(help="First steered seed (fresh seeds confirm a checkpoint picked on the usual 10000..).")] = 10_000,
    tasks: Annotated[str, typer.Option(help="Comma-separated tasks for autonomous runs.")] = "block_bowl,language_blocks,scattered_blocks",
    language_seeds: Annotated[Optional[int], typer.Option(help="Seeds per language_blocks instruction.")] = None,
    execute: Annotated[int, typer.Option(help="Actions executed per chunk.")] = 4,
    max_steps: Annotated[Optional[int], typer.Option(help="Control steps per episode (default: the task's own limit, 600 for block tasks).")] = None,
    grammar: Annotated[bool, typer.Option(help="Grammar-constrained decoding.")] = True,
    sample: Annotated[bool, typer.Option(help="Sample free tokens (else greedy); see --sample-first/--sample-chunks.")] = False,
    temperature: Annotated[float, typer.Option(help="Sampling temperature.")] = 1.0,
    top_p: Annotated[float, typer.Option(help="Sampling top-p.")] = 1.0,
    sample_first: Annotated[Optional[int], typer.Option(help="With --sample: sample only each chunk's first N action tokens.")] = None,
    sample_chunks: Annotated[Optional[int], typer.Option(help="With --sample: sample only the episode's first N chunks.")] = None,
    w: Annotated[int, typer.Option(help="Steering window width (tokens).")] = 2,
    b: Annotated[int, typer.Option(help="Steering window start (tokens).")] = 0,
    rule: Annotated[str, typer.Option(help="Steering rule: fixed, soft[:beta=4,sigma=4], adaptive[:tau=0.5] (docs/policy.md).")] = "fixed",
    magnitude: Annotated[float, typer.Option(help="Steering speed (m/s).")] = 1.0,
    steer_s: Annotated[float, typer.Option(help="Seconds of steering at the episode start.")] = 1.0,
    workers: Annotated[int, typer.Option(help="Parallel processes.")] = 1,
    batch: Annotated[int, typer.Option(help="Episodes per worker in lockstep, their decodes batched: the same rows as one at a time, more episodes per core-hour (docs/batching.md).")] = 1,
    out: Annotated[Optional[Path], typer.Option(help="Directory for eval.json and episodes.jsonl.")] = None,
) -> None:
    """Run the embedded policy closed-loop in the sim: success, failure modes, picks, SIR, latency."""
    from .training.evaluate import EvalConfig, evaluate

    from tokensteer_policy.policy_dir import PolicyDir

    cfg = EvalConfig(checkpoint=checkpoint or PolicyDir.embedded().root, seeds=seeds, steer_seeds=steer_seeds, steer_seed_base=steer_seed_base,
                     tasks=tuple(t.strip() for t in tasks.split(",") if t.strip()), language_seeds=language_seeds,
                     execute=execute, max_steps=max_steps, grammar=grammar, sampling="sample" if sample else "greedy",
                     temperature=temperature, top_p=top_p, sample_first=sample_first, sample_chunks=sample_chunks,
                     w=w, b=b, rule=rule, magnitude=magnitude, steer_s=steer_s, workers=workers, batch=batch, out=out)
    typer.echo(json.dumps(evaluate(cfg, report=typer.echo)["results"], indent=2))


@app.command()
def soup(
    dirs: Annotated[list[Path], typer.Argument(help="Two or more trained policy directories (same ancestor, data and tokenizers).")],
    out: Annotated[Path, typer.Option(help="New policy directory for the averaged weights.")],
    grow: Annotated[bool, typer.Option(help="Ingredients shallower than the first join with identity layers (e.g. a deepened fine-tune and its ancestor).")] = False,
) -> None:
    """Average the weights of trained policy directories (a model soup); everything else must be identical."""
    from .training.soup import SoupError, average

    try:
        typer.echo(f"averaged {len(dirs)} policies into {average(dirs, out, grow=grow)}")
    except SoupError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc


@app.command()
def compare(
    a: Annotated[Path, typer.Argument(help="An evaluation directory (tokensteer eval --out A).")],
    b: Annotated[Path, typer.Argument(help="An evaluation of the same episodes (tokensteer eval --out B).")],
) -> None:
    """Two evaluations of the same seeds side by side: rates with 95 % intervals, McNemar's exact test on the pairs."""
    from .training.compare import MismatchedEvaluations, compare as compare_evaluations, table

    try:
        typer.echo(table(compare_evaluations(a, b), f"A ({a})", f"B ({b})"))
    except (MismatchedEvaluations, FileNotFoundError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc


@app.command()
def diagnose(
    checkpoint: Annotated[Optional[Path], typer.Option(help="Trained policy directory; default: the embedded policy.")] = None,
    coupling_seeds: Annotated[int, typer.Option(help="Start states per direction for the coupling test (0: skip).")] = 10,
    commitment_seeds: Annotated[int, typer.Option(help="Episodes per direction and distance for the commitment test (0: skip).")] = 5,
    distances: Annotated[str, typer.Option(help="Comma-separated scripted displacements (m) for the commitment test.")] = "0.04,0.08,0.12",
    w: Annotated[int, typer.Option(help="Tokens forced in the coupling test.")] = 2,
    magnitude: Annotated[float, typer.Option(help="Steering speed (m/s).")] = 1.0,
    execute: Annotated[int, typer.Option(help="Actions executed per chunk (commitment episodes).")] = 4,
    workers: Annotated[int, typer.Option(help="Parallel processes.")] = 1,
    out: Annotated[Optional[Path], typer.Option(help="Directory for diagnose.json and rows.jsonl.")] = None,
) -> None:
    """Coupling and commitment: two quick diagnostics that predict steered SIR (see docs/embedded-policy.md)."""
    from tokensteer_policy.policy_dir import PolicyDir

    from .training.diagnose import DiagnoseConfig, diagnose as run_diagnose

    cfg = DiagnoseConfig(checkpoint=checkpoint or PolicyDir.embedded().root, coupling_seeds=coupling_seeds,
                         commitment_seeds=commitment_seeds,
                         distances=tuple(float(d) for d in distances.split(",") if d.strip()), w=w,
                         magnitude=magnitude, execute=execute, workers=workers, out=out)
    typer.echo(json.dumps(run_diagnose(cfg, report=typer.echo)["results"], indent=2))


@app.command()
def demo(
    direction: Annotated[str, typer.Option(help="Block to steer toward: left, right, forward or back.")] = "forward",
    seed: Annotated[int, typer.Option(help="Scene seed.")] = 0,
    magnitude: Annotated[float, typer.Option(help="Steering speed (m/s); the paper's experiment used 1.0.")] = 1.0,
    window_width: Annotated[int, typer.Option(help="Injection window w (tokens).")] = 2,
    window_start: Annotated[int, typer.Option(help="Injection start b (action-token index).")] = 0,
    max_steps: Annotated[int, typer.Option(help="Episode timeout in 15 Hz steps (the block tasks' own limit, as in eval).")] = 600,
    execute: Annotated[Optional[int], typer.Option(help="Actions of each chunk executed before the next query (default: the policy's own; embedded: 4).")] = None,
    out: Annotated[Path, typer.Option(help="Where the summary, plot and video go.")] = Path("runs/demo"),
    fast: Annotated[bool, typer.Option(help="Run the sim as fast as possible instead of at 15 Hz wall clock.")] = False,
    policy: Annotated[Optional[Path], typer.Option(help="Policy directory to serve (e.g. one `tokensteer convert openpi` wrote); default: the embedded policy.")] = None,
) -> None:
    """Bring every service up, run one steered block_bowl episode, and report what happened."""
    from .demo import DemoOptions, run_demo

    options = DemoOptions(direction=direction, seed=seed, magnitude=magnitude, window_width=window_width, window_start=window_start,
                          max_steps=max_steps, execute_steps=execute, out_dir=out, real_time=not fast, policy=policy)
    summary = run_demo(options, report=lambda line: typer.echo(f"[demo] {line}"))
    typer.echo(json.dumps(summary, indent=2))


@app.command()
def experiment(
    name: Annotated[str, typer.Argument(help="window, start-index, entropy, language, user-study, user-sensitivity, or all; `report DIR` writes DIR's report again from its records.")],
    directory: Annotated[Optional[Path], typer.Argument(help="With `report`: a run's directory (one experiment's, or `all`'s).")] = None,
    trials: Annotated[Optional[int], typer.Option(help="Trials per cell (default: each experiment's quick count; see the report).")] = None,
    seed_base: Annotated[Optional[int], typer.Option(help="First seed (default: each experiment's own).")] = None,
    out: Annotated[Optional[Path], typer.Option(help="Output directory (default runs/experiments/NAME); an existing one is resumed.")] = None,
    policy: Annotated[Optional[Path], typer.Option(help="Trained policy directory (checkpoint/, text_tokenizer/, fast_tokenizer/); default: the shipped embedded policy.")] = None,
    execute: Annotated[Optional[int], typer.Option(help="Actions of each chunk the sim runs before the next query (default: the policy's spec).")] = None,
    max_steps: Annotated[Optional[int], typer.Option(help="Episode limit in 15 Hz steps (default: each experiment's).")] = None,
    paper: Annotated[bool, typer.Option(help="The paper's trial counts and time limits instead of the quick defaults.")] = False,
    real_time: Annotated[bool, typer.Option(help="Step the sim at 15 Hz wall clock (still lockstep on sim time) instead of as fast as possible.")] = False,
    connect: Annotated[Optional[str], typer.Option(help="Join the router at this endpoint instead of starting services (needs --namespace).")] = None,
    namespace: Annotated[Optional[str], typer.Option(help="Namespace of the deployment to join.")] = None,
    condition: Annotated[Optional[list[str]], typer.Option(help="Extra steering row for window / start-index: LABEL:field=value,... (SteeringControl fields). Repeatable.")] = None,
    sample_first: Annotated[Optional[int], typer.Option(help="Policy samples each chunk's first N action tokens (greedy after), for multi-modal autonomous runs.")] = None,
    sample_chunks: Annotated[Optional[int], typer.Option(help="With --sample-first: only the episode's first N chunks.")] = None,
    fresh: Annotated[bool, typer.Option(help="Discard the records in --out and start over.")] = False,
    robots: Annotated[int, typer.Option(help="Sims running trials at once against the one policy, which batches their decodes (each trial's record is the one it gets alone).")] = 1,
) -> None:
    """Run one of the paper's experiments over the real services (sim time, lockstep) and write DIR/report.md."""
    from .experiments.base import Condition, Params
    from .experiments.run import names_for, regenerate, run_experiments
    from .experiments.runner import DeploymentOptions

    if name == "report":
        from .experiments.metrics import RecordError

        if directory is None:
            raise typer.BadParameter("`tokensteer experiment report DIR` needs the run's directory")
        try:
            for path in regenerate(directory):
                typer.echo(str(path))
        except (FileNotFoundError, RecordError, ValueError, KeyError) as exc:
            typer.echo(f"[experiment] report: {exc}", err=True)
            raise typer.Exit(2) from None
        return
    if directory is not None:
        raise typer.BadParameter(f"a directory is for `report` only; use --out for where {name} writes")
    try:
        names_for(name)
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None

    from .client import Sampling

    sampling = Sampling("sample", first=sample_first, chunks=sample_chunks, seed=0) if sample_first is not None else None
    try:
        params = Params(trials=trials, seed_base=seed_base, max_steps=max_steps, paper=paper,
                        conditions=tuple(Condition.parse(c) for c in condition or ()))
    except ValueError as exc:
        raise typer.BadParameter(str(exc)) from None
    options = DeploymentOptions(policy=policy, execute=execute, real_time=real_time, sampling=sampling,
                                connect=[connect] if connect else None, namespace=namespace, robots=robots)
    from .client import DeploymentError
    from .experiments.runner import TrialError
    from .experiments.store import SettingMismatch

    try:
        summary = run_experiments(name, params, options, out or Path("runs/experiments") / name,
                                  fresh=fresh, report=lambda line: typer.echo(f"[experiment] {line}", err=True))
    except (LaunchError, DeploymentError, TrialError, SettingMismatch, ValueError) as exc:  # RecordError is a ValueError
        typer.echo(f"[experiment] stopped: {exc} (run the same command again to resume)", err=True)
        raise typer.Exit(1) from None
    typer.echo(json.dumps(summary, indent=2))


convert_app = typer.Typer(no_args_is_help=True, help="Convert other frameworks' π0-FAST checkpoints into a policy directory.")
app.add_typer(convert_app, name="convert")


@convert_app.command("openpi")
def convert_openpi_cmd(
    src: Annotated[Path, typer.Argument(help="openpi checkpoint directory on local disk (holding params/ and assets/), e.g. a copy of gs://openpi-assets/checkpoints/pi0_fast_droid.")],
    dst: Annotated[Path, typer.Argument(help="New policy directory to write (checkpoint/, and the tokenizer directories when given).")],
    text_tokenizer: Annotated[Optional[Path], typer.Option(help="PaliGemma's text tokenizer directory (google/paligemma-3b-pt-224's tokenizer files) to place beside the checkpoint.")] = None,
    fast_tokenizer: Annotated[Optional[Path], typer.Option(help="The FAST processor directory (physical-intelligence/fast) to place beside the checkpoint.")] = None,
    standin_tokenizers: Annotated[bool, typer.Option(help="Build this project's stand-in tokenizers instead (byte-level text ids as in the openpi test fixture): for tests, never for real weights.")] = False,
    dtype: Annotated[str, typer.Option(help="Weights dtype in model.safetensors: float32 or bfloat16.")] = "float32",
    asset_id: Annotated[Optional[str], typer.Option(help="Which assets/<asset_id>/norm_stats.json (default: the only one).")] = None,
    overwrite: Annotated[bool, typer.Option(help="Replace DST if it exists.")] = False,
    verify_load: Annotated[bool, typer.Option(help="Finish with a strict load of the written weights.")] = True,
) -> None:
    """Convert an openpi π0-FAST checkpoint (JAX/orbax, e.g. pi0_fast_droid) into a policy directory
    that `TOKENSTEER_BACKEND=checkpoint TOKENSTEER_POLICY_DIR=DST` serves, in openpi's decode layout."""
    from tokensteer_policy.convert import ConversionError, convert_openpi

    try:
        result = convert_openpi(src, dst, text_tokenizer=text_tokenizer, fast_tokenizer=fast_tokenizer,
                                standin_tokenizers=standin_tokenizers, dtype=dtype, asset_id=asset_id,
                                overwrite=overwrite, verify_load=verify_load,
                                report=lambda line: typer.echo(f"[convert] {line}", err=True))
    except ConversionError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    typer.echo(json.dumps(result.summary(), indent=2))


from .bci.cli import register as _register_bci  # noqa: E402

_register_bci(app)  # bci-neural, bci-decoder, bci-demo
