"""``rig live CHECKPOINT --video FILE | --session SESSION``: track a person online from a video or the wall camera."""

from __future__ import annotations

import argparse
from pathlib import Path


def cmd_live(args: argparse.Namespace) -> int:
    from model.errors import ModelInputError
    from nlos_core.errors import ConfigError

    if args.video is None and args.session is None:
        raise ConfigError("rig live options", "--video/--session", "give a video file (--video) or a session "
                          "whose camera to read (--session)")
    if args.window < 1:
        raise ConfigError("rig live options", "--window", f"expected an integer >= 1, got {args.window}")
    import numpy as np
    import torch

    from model.checkpoint import load_model
    from model.evaluate import parse_device, resolve_checkpoint
    from model.live import OnlineTracker
    from rig.live.frames import camera_frames, video_frames
    from rig.live.run import plot_track, run_live
    from rig.session.manifest import load_session

    sess = load_session(Path(args.session)) if args.session else None
    sizes = args.room_size if args.room_size else (sess.room_size_m if sess else None)
    room = (float(sizes[0]), float(sizes[1])) if sizes is not None else None
    if room is not None and min(room) <= 0:
        raise ConfigError("rig live options", "--room-size", f"expected two sizes W D > 0 in metres, got {room}")
    device = parse_device(args.device)
    ckpt_path = resolve_checkpoint(Path(args.checkpoint))
    net, ckpt = load_model(ckpt_path, map_location=device)
    start = None
    if getattr(net, "needs_start", False):
        if args.start_m is None or room is None:
            raise ModelInputError(f"{ckpt_path}: a {getattr(net, 'model_name', 'P-Net')} model accumulates "
                                  "velocities from the true start: give --start-m X Y and the room size")
        start = np.asarray(args.start_m, dtype=np.float64) / np.asarray(room)
    tracker = OnlineTracker(net, mode=args.mode, window=args.window, device=device, start_xy=start)
    image_size = ((ckpt.get("config") or {}).get("data") or {}).get("image_size")
    prepare = None
    if image_size is not None and int(image_size) != args.size:
        from model.data import to_frames

        def prepare(img: np.ndarray) -> torch.Tensor:  # the trainer's resize of (3, S, S) uint8 frames
            return to_frames(img[:, None], int(image_size))[0]

    if args.video:
        spec = sess.cameras.wall if sess is not None else None
        frames = video_frames(Path(args.video), spec=spec, size_px=args.size)
        source = str(args.video)
    else:
        assert sess is not None
        frames = camera_frames(sess, args.camera, size_px=args.size, replay="fast" if args.fast else "realtime")
        source = f"{sess.folder} camera {args.camera}"
    out = Path(args.out) if args.out else Path("live_track.csv")
    print(f"tracking {source} with {getattr(net, 'model_name', type(net).__name__)} ({args.mode}"
          + (f", window {tracker.window}" if args.mode == "windowed" else "") + f"); positions after "
          f"{tracker.warmup} warm-up frames" + ("" if room else "; no room size: positions in route units"))
    with torch.no_grad():  # scoped: `main` may run inside a notebook or a test that trains afterwards
        result = run_live(tracker, frames, room_size_m=room, csv_path=out, prepare=prepare,
                          echo=None if args.every == 0 else print, every=max(args.every, 1), progress=not args.quiet)
    if args.plot and result.frames_in:
        plot_track(result.track, Path(args.plot), room, title=f"rig live: {source}")
    status = "stopped (Ctrl-C)" if result.interrupted else "done"
    if result.frames_in == 0:
        print(f"{status}: the source gave no frame; nothing written")
        return 0 if result.interrupted else 1
    print(f"{status}: {result.frames_in} frames in {result.seconds:.1f} s ({result.fps:.1f} fps), "
          f"{len(result.track)} positions written to {out}" + (f", plot {args.plot}" if args.plot else ""))
    return 0


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "live", help="track online from a video file or the session's wall camera (positions as they arrive)",
        description="Frames are cropped and resized exactly as `rig process` packages clips (the session's "
                    "cameras.wall.crop; without a session the centred square), fed one at a time to the model "
                    "(the warm-up frames first) and each position is printed and written to the CSV "
                    "(frame,t_s,x_m,y_m,x_route,y_route). Ctrl-C stops and keeps what was tracked.")
    p.add_argument("checkpoint", help="checkpoint file, or a run folder (meaning RUN/best.pt)")
    p.add_argument("--video", help="video file of the wall to track from")
    p.add_argument("--session", help="session folder: its wall crop and room size (and, without --video, its camera)")
    p.add_argument("--camera", default="wall", help="camera of the session to read (default wall)")
    p.add_argument("--fast", action="store_true", help="a file-source camera replays as fast as it decodes")
    p.add_argument("--mode", default="batch1", choices=("batch1", "windowed"),
                   help="batch1: each position at once; windowed: encoders over --window frames (faster on CPU)")
    p.add_argument("--window", type=int, default=4, help="frames per window in windowed mode (default 4)")
    p.add_argument("--room-size", type=float, nargs=2, metavar=("W", "D"),
                   help="room size in metres (default: the session's room_size_m)")
    p.add_argument("--start-m", type=float, nargs=2, metavar=("X", "Y"),
                   help="P-Net only: the true position (m) at the first tracked frame")
    p.add_argument("--size", type=int, default=128, help="clip frame size the dataset was packaged at (default 128)")
    p.add_argument("--out", help="track CSV to write (default live_track.csv)")
    p.add_argument("--plot", help="PNG of the track to write at the end")
    p.add_argument("--every", type=int, default=1, help="print every N-th position (0: none; default 1)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or cuda:N (default cpu)")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_live)
