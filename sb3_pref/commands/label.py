"""``sb3-pref label``: label segment pairs by hand in a local web page."""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import time
import webbrowser
from pathlib import Path
from typing import Any

from sb3_pref.commands.common import RANDOM_SEED_HELP, resolve_seed
from sb3_pref.label.render import RENDERERS, metaworld_env_name, physics_env_name
from sb3_pref.label.select import SELECT_METHODS
from sb3_pref.label.server import LabelServer, _loopback, resolve_bind_address
from sb3_pref.label.session import FRAME_SIZES, MAX_BUDGET, MAX_PREFETCH, LabelSession, validate_options
from sb3_pref.pipeline import FeedbackConfig, Pipeline, PipelineConfig, load_dataset
from sb3_pref.reward.ensemble import RewardEnsemble
from sb3_pref.utils import DataError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--dataset", required=True,
                        help="offline dataset: .npz, LiRE .pkl, D4RL .hdf5 or a Minari folder (as zoo/train.py --dataset)")
    parser.add_argument("--env", default=None,
                        help="env name for rendering when the dataset does not record it (e.g. box-close for a LiRE file)")
    parser.add_argument("--out", required=True, help="labels file (.csv or .parquet); the same --out resumes a session")
    parser.add_argument("--n", type=int, default=50, help="labeling budget: number of pairs to answer (default 50)")
    parser.add_argument("--select", choices=SELECT_METHODS, default="random",
                        help="random: uniform random pairs (as the paper's labeled set); disagreement: the pairs the "
                             "score ensemble (--score-model or --score-labels) is least sure about")
    parser.add_argument("--score-model", default=None, help="RewardEnsemble file, for --select disagreement")
    parser.add_argument("--score-labels", default=None,
                        help="labels (any importable format) to fit the score ensemble on, for --select disagreement: "
                             "the pipeline's score stage (7 x MR-exp, 200 epochs; shared cache with sb3-pref train)")
    parser.add_argument("--seed", type=int, default=0, help=f"seed (default 0; {RANDOM_SEED_HELP})")
    parser.add_argument("--segment-length", type=int, default=25)
    parser.add_argument("--split", default="train", choices=("train", "val", "test", "all"),
                        help="episodes to draw pairs from (default train, as the paper)")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1: this machine only)")
    parser.add_argument("--port", type=int, default=0, help="port (default 0: any free port)")
    parser.add_argument("--no-browser", action="store_true", help="print the URL but do not open a browser")
    parser.add_argument("--renderer", choices=RENDERERS, default="auto",
                        help="auto: MuJoCo scene for MetaWorld datasets, else a trajectory plot")
    parser.add_argument("--camera", default="corner", help="MetaWorld camera (default corner)")
    parser.add_argument("--render-quality", choices=("fast", "full"), default="fast",
                        help="fast: no shadows/reflections/multisampling (7-12x faster on a CPU); full: MuJoCo defaults")
    parser.add_argument("--frame-size", type=int, default=160, help="frame width and height in pixels (default 160)")
    parser.add_argument("--prefetch", type=int, default=3, help="pairs to render ahead of the person (default 3, at most 16)")
    parser.add_argument("--exit-when-done", action="store_true", help="stop the server once the budget is answered")
    parser.add_argument("--force", action="store_true", help="start over even if --out exists without a label log")
    parser.add_argument("--verbose", action="store_true", help="log every request")
    parser.add_argument("--trust-pickle", action="store_true",
                        help="load a pickled --dataset (LiRE .pkl) in full; by default only numpy arrays and builtin "
                             "containers load, because a pickle can run code (docs/formats.md#pickles-and-trust)")
    parser.add_argument("--max-threads", type=int, default=16,
                        help="connections served at once (default 16); one more gets HTTP 503")
    parser.add_argument("--timeout", type=float, default=30.0,
                        help="seconds a request may take to arrive whole, and a connection may stay idle (default 30)")


def _load_score_model(path: str) -> Any:
    return RewardEnsemble.load(path)


def _fit_score_model(args: argparse.Namespace, dataset: Any) -> Any:
    """The pipeline's score stage on ``--score-labels`` (cached like every score ensemble)."""
    config = PipelineConfig(
        env=args.env or str(dataset.metadata.get("env") or "dataset"), seed=args.seed,
        feedback=FeedbackConfig(segment_length=args.segment_length), reward=None,
    ).validate()  # fmt: skip
    return Pipeline(config, dataset, args.score_labels).score().output


def check_arguments(args: argparse.Namespace) -> None:
    """The checks that need no dataset, before anything is read or written (``DataError`` naming the flag)."""
    if args.n < 1:
        raise DataError(f"the labeling budget must be positive, got {args.n}", field="--n")
    if args.n > MAX_BUDGET:
        raise DataError(f"the labeling budget must be at most {MAX_BUDGET}, got {args.n}", field="--n")
    if args.segment_length < 1:
        raise DataError(f"must be a positive number of steps, got {args.segment_length}", field="--segment-length")
    if not 0 <= args.port <= 65535:
        raise DataError(f"must be in [0, 65535], got {args.port}", field="--port")
    lo, hi = FRAME_SIZES
    if not lo <= args.frame_size <= hi:
        raise DataError(f"must be in [{lo}, {hi}], got {args.frame_size}", field="--frame-size")
    if not 0 <= args.prefetch <= MAX_PREFETCH:
        raise DataError(f"must be in [0, {MAX_PREFETCH}], got {args.prefetch}", field="--prefetch")
    if not 1 <= args.max_threads <= 1024:
        raise DataError(f"must be in [1, 1024], got {args.max_threads}", field="--max-threads")
    if not (math.isfinite(args.timeout) and 0 < args.timeout <= 3600):
        raise DataError(f"must be a number of seconds in (0, 3600], got {args.timeout}", field="--timeout")
    if Path(args.out).suffix not in (".csv", ".parquet"):
        raise DataError(f"unknown labels file type {Path(args.out).suffix!r}; use .csv or .parquet", field="--out")
    if args.score_model and args.score_labels:
        raise DataError("give --score-model or --score-labels, not both", field="--score-labels")
    if args.select == "disagreement" and not (args.score_model or args.score_labels):
        raise DataError("--select disagreement needs --score-model PATH or --score-labels FILE", field="--score-model")


def _serve_until_stopped(server: Any, session: Any, args: argparse.Namespace) -> None:
    """Block until Ctrl-C, SIGTERM or (with --exit-when-done) the budget is answered."""
    try:
        while True:
            time.sleep(0.25)
            if args.exit_when_done and session.done:
                break
    except KeyboardInterrupt:
        pass


def run(args: argparse.Namespace) -> int:
    """Validate every input, then bind the socket, then open the session (the first write): a start that fails
    leaves no file behind, and a resumed session's files unchanged."""
    check_arguments(args)
    resolve_seed(args)
    _, address = resolve_bind_address(args.host)
    dataset = load_dataset(args.env or "", args.dataset, trust_pickle=args.trust_pickle)
    if args.env:
        dataset.metadata["env"] = args.env
    validate_options(dataset, args.n, args.segment_length, args.split, args.prefetch, args.frame_size, flags=True)
    mujoco_scene = metaworld_env_name(dataset.metadata.get("env"), dataset.metadata.get("suite")) is not None
    if args.renderer == "mujoco" and not (mujoco_scene or physics_env_name(dataset) is not None):
        raise DataError(
            f"mujoco renders MetaWorld tasks and datasets with recorded physics states (DMControl, gymnasium MuJoCo "
            f"collected by sb3_pref.collect_dataset), and this dataset's env is {dataset.metadata.get('env')!r} without "
            "them; use --renderer plot (or auto), or name the task with --env", field="--renderer",
        )
    score_model = _load_score_model(args.score_model) if args.score_model else None
    if args.score_labels:
        score_model = _fit_score_model(args, dataset)
    server = LabelServer(None, args.host, args.port, verbose=args.verbose, max_threads=args.max_threads,
                         timeout=args.timeout)
    if not _loopback(address):
        where = "every IPv4 address" if address == "0.0.0.0" else "every address" if address == "::" else args.host
        print(f"warning: listening on {where}: other machines can reach the page (the token still guards it)",
              file=sys.stderr, flush=True)
    try:
        session = LabelSession(
            dataset, args.out, n=args.n, select=args.select, seed=args.seed, segment_length=args.segment_length,
            score_model=score_model, renderer=args.renderer, prefetch=args.prefetch, split=args.split,
            force=args.force, frame_size=args.frame_size, dataset_path=args.dataset,
            render_options={"camera": args.camera, "quality": args.render_quality},
        )
    except BaseException:
        server.close(close_session=False)
        raise
    server.attach(session)
    if session.resumed_answers_:
        print(f"Resuming {session.out}: {session.resumed_answers_} of {session.n} pairs already answered.", flush=True)
    if session.renderer.note:
        print(f"note: {session.renderer.note}", flush=True)
    print(f"Labeling page: {server.url}", flush=True)
    print(f"Labels go to {Path(session.out).resolve()} (log: {session.store.log_path.name}). Ctrl-C to stop.", flush=True)

    def _stop(signum: int, frame: Any) -> None:
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, _stop)
    try:
        server.start()
        if not args.no_browser:
            webbrowser.open(server.url)
        _serve_until_stopped(server, session, args)
    finally:
        server.close()
        if previous is not None:  # None: a handler not installed from Python, which cannot be restored
            signal.signal(signal.SIGTERM, previous)
    print(f"{session.store.n_answered} of {session.n} pairs answered; saved to {os.fspath(session.out)}", flush=True)
    return 0
