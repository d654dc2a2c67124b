# sparseposer-daemon configuration (use with: sparseposer-daemon run --config config.yaml)
#
# Every key is optional: what is left out keeps the default shown here. Command-line options
# override the file (e.g. --output, --engine, --log). Relative paths are relative to this file.
# An unknown key or a value of the wrong type stops the daemon with one line naming the key.

# Where the six devices come from: openvr (live SteamVR) or replay (a recorded pose log).
backend: openvr
# The pose log for the replay backend (or pass --log FILE, which also selects replay).
log: null
# Replay at the log's own clock (true) or as fast as possible (false).
realtime: true
# Replay: start over at the end.
loop: false

# The calibration from `sparseposer-daemon calibrate` (default: the per-user config folder,
# $XDG_CONFIG_HOME or ~/.config/sparseposer/calibration.yaml, or %APPDATA%\sparseposer\calibration.yaml on Windows).
# calibration: calibration.yaml

# Pose engine: onnx (SparsePoser through onnxruntime, the product) or ik (analytic IK baseline).
engine: onnx
# The ONNX model: a folder from sparseposer-export (default: the bundled model/default/).
# model: ../model/default
# Inference threads (one keeps the tick p99 low on small machines).
threads: 1

# Ticks per second (SteamVR devices are polled, the body is streamed, at this rate). The onnx engine runs
# only at its model's frame rate (60 for the shipped model; anything else is refused); --engine ik takes any.
rate_hz: 60

# Tracking loss: a short gap is bridged (the device's last motion carried on for 0.1 s, then riding with the
# body under follow, frozen in place under hold and freeze); after hold_s seconds the device counts as lost (the model
# was trained on sensors frozen for up to half a second): the daemon says so once and keeps the avatar stable:
#   follow - the lost device's joint rides along with the body (default)
#   hold   - it stays where it was in the room
#   freeze - the whole avatar freezes until the device is back
# When it returns it is blended back in over at least resume_blend_frames frames (no jump).
hold_s: 0.5
lost_policy: follow
resume_blend_frames: 10

# After the network and its learned IK, a reach step puts the hands, feet and head exactly where their
# devices are (false: the paper's learned IK alone, for comparison).
reach: true

# Before the reach, the network's body is steadied from frame to frame (an adaptive low-pass that opens
# with speed, so fast motion keeps no lag): 0 is off, up to below 1; models exported with it only; off with
# reach: false (the paper's chain).
smoothing: 0.5

# Right after calibration, while every device is still where the calibration saw it (within 2 cm), the
# torso (spine, chest, neck, clavicles) is the calibration's own T-pose; it is let go for good as you move
# (2-8 cm) or a device stops tracking. Off with reach: false (the paper's chain).
calibration_hold: true

# The plausibility gate: a device pose is believed only if its rotation is a rotation and it is
# within room_m of the tracking-space origin, within body_reach_m of the headset (body devices), and
# no faster than max_device_speed_m_s from its last believed pose. Anything else counts as lost
# tracking (held, as above), is reported once and counted in the statistics.
room_m: 30
max_device_speed_m_s: 20
body_reach_m: 2.5

# Where the body goes; several outputs at once are fine. host/port default to the kind's defaults.
outputs:
  # VMC protocol: Unity (EVMC4U), VSeeFace, VNyan, Blender (VMC4B), ... Default 127.0.0.1:39539.
  - kind: vmc
    host: 127.0.0.1
    port: 39539
    # What bone positions carry (docs/outputs.md): none (rest offsets; the root carries the motion, so a
    # crouch lowers the hips whether or not the receiver applies bone positions), hips, or all.
    bone_positions: none
    # An avatar's UpperChest: auto (sent when the avatar has one) or omit.
    upper_chest: auto
    # The VRM (0.x or 1.0) the receiver shows: rotations in its own bone frames, positions in its
    # proportions (needs the [avatar] extra). Or set the top-level avatar: key / --avatar for every VMC output.
    # avatar: my_avatar.vrm
    # root: floor        # with bone_positions hips/all: the root on the floor under the hips, or at the origin
  # VRChat OSC trackers. Default 127.0.0.1:9000 (VRChat on this PC; a Quest's IP address for standalone).
  - kind: vrchat
    host: 127.0.0.1
    port: 9000
    # Trackers sent, in slot order 1..8 (VRChat accepts up to 8):
    # hip, chest, left_foot, right_foot, left_knee, right_knee, left_elbow, right_elbow, or "all".
    # Default: what SteamVR's hip and foot VIVE Trackers do not already give VRChat.
    trackers: [chest, left_knee, right_knee]
    # /tracking/trackers/head/* for VRChat to align its tracking space with your head.
    send_head: true

# The VRM your VMC receiver shows, for every VMC output (relative to this file); null: none.
avatar: null
# The live 3D view of the body and the devices on http://127.0.0.1:view_port (needs the [view] extra).
view: false
view_port: 8080

# No live status line on the terminal.
quiet: false
# Write the final statistics (rate, latency percentiles, overruns, device losses) as JSON at exit.
stats_json: null
# Write what was reconstructed as a BVH at exit (the last 10 minutes at most).
bvh_out: null
# Stop after this many seconds (null: until Ctrl+C, or the end of a replayed log).
duration_s: null
