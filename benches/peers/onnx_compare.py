#!/usr/bin/env python3
"""Compare the RSU policy (`rsu forward`) with ONNX Runtime on the same `.rsuw` weights.

1. Read the weight file with a reader written from `weights/FORMAT.md` alone.
2. Build the network that page describes as an ONNX graph (weights as initializers).
3. Run both on the same seeded random observations and check the actions agree (<= 1e-4).
4. Time both, single sample and batch 3, in the same run, and print the ratio; also time a
   trivial Identity graph so the Python-side cost of one `sess.run` call is visible.

Usage: onnx_compare.py --rsu PATH/TO/rsu WEIGHTS.rsuw [--samples N] [--iters N]
`benches/peers/run.sh` sets up the environment and calls this.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import struct
import subprocess
import sys
import tempfile
import time
import zlib
from dataclasses import dataclass

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

# --- Observation layout (runtime/src/obs.rs, version 2) ------------------------------------------

OBS_DIM = 182
CORE = range(0, 15)
VEH_AT, VEH_DIM, K_VEH = 15, 17, 8
PED_AT, PED_DIM, P_PED = 151, 6, 4
ROLE = range(175, 178)
CTX = range(178, 182)
EGO_INDICES = [*CORE, *ROLE, *CTX]  # ego token = o_core ‖ o_role ‖ o_ctx
EGO_DIM = len(EGO_INDICES)  # 22
PRESENT_INDICES = [VEH_AT + VEH_DIM * k for k in range(K_VEH)] + [PED_AT + PED_DIM * p for p in range(P_PED)]
N_TOKENS = 1 + K_VEH + P_PED  # 13
MASK_NEG = -1e9  # additive bias of a padding token
ACTION_DIM = 2

# --- The .rsuw reader (weights/FORMAT.md, version 1) ---------------------------------------------

MAGIC = b"RSUW\r\n\x1a\n"
VERSION = 1
HEADER_SIZE = 256
ENTRY_SIZE = 64
ALIGN = 64


class FormatError(Exception):
    pass


@dataclass
class WeightFile:
    role: int
    layout_hash: int
    obs_dim: int
    ego_dim: int
    veh_dim: int
    ped_dim: int
    veh_tokens: int
    ped_tokens: int
    action_dim: int
    hidden: list[int]
    d_model: int
    heads: int
    action_low: np.ndarray
    action_high: np.ndarray
    tensors: dict[str, np.ndarray]


def expected_shapes(h: WeightFile) -> dict[str, tuple[int, ...]]:
    """The tensor set and shapes the header implies (FORMAT.md, "The network and its tensors")."""
    shapes: dict[str, tuple[int, ...]] = {}
    width_in = h.obs_dim
    for i, width in enumerate(h.hidden):
        shapes[f"trunk.{i}.weight"] = (width, width_in)
        shapes[f"trunk.{i}.bias"] = (width,)
        width_in = width
    shapes["head.weight"] = (h.action_dim, width_in)
    shapes["head.bias"] = (h.action_dim,)
    d = h.d_model
    if d > 0:
        for kind, dim in (("ego", h.ego_dim), ("veh", h.veh_dim), ("ped", h.ped_dim)):
            shapes[f"embed.{kind}.weight"] = (d, dim)
            shapes[f"embed.{kind}.bias"] = (d,)
        for proj in ("q", "k", "v"):
            shapes[f"attn.{proj}.weight"] = (d, d)
            shapes[f"attn.{proj}.bias"] = (d,)
        shapes["attn.out.weight"] = (width_in, d)
        shapes["attn.out.bias"] = (width_in,)
    return shapes


def read_rsuw(path: str) -> WeightFile:
    data = open(path, "rb").read()

    # 1. magic and version
    if len(data) < 16 or data[:8] != MAGIC:
        raise FormatError("not a .rsuw file (bad magic)")
    (version,) = struct.unpack_from("<I", data, 8)
    if version != VERSION:
        raise FormatError(f"format version {version}, this reader reads {VERSION}")

    # 2. sizes
    if len(data) < HEADER_SIZE:
        raise FormatError("truncated header")
    header_size, file_size = struct.unpack_from("<IQ", data, 12)
    if header_size != HEADER_SIZE:
        raise FormatError(f"header_size {header_size}, expected {HEADER_SIZE}")
    if file_size != len(data):
        raise FormatError(f"file_size {file_size} but the file has {len(data)} bytes")

    # 3. checksum
    (stored_crc,) = struct.unpack_from("<I", data, file_size - 4)
    actual_crc = zlib.crc32(data[: file_size - 4])
    if stored_crc != actual_crc:
        raise FormatError(f"CRC-32 mismatch: stored {stored_crc:#010x}, computed {actual_crc:#010x}")

    # 4. header fields
    (layout_hash,) = struct.unpack_from("<Q", data, 24)
    (role, obs_dim, ego_dim, veh_dim, ped_dim, veh_tokens, ped_tokens, action_dim, hidden_layers) = (
        struct.unpack_from("<9I", data, 32)
    )
    hidden_all = list(struct.unpack_from("<4I", data, 68))
    d_model, heads = struct.unpack_from("<II", data, 84)
    action_low = np.frombuffer(data, "<f4", 2, 92).astype(np.float32)
    action_high = np.frombuffer(data, "<f4", 2, 100).astype(np.float32)
    (tensor_count,) = struct.unpack_from("<I", data, 108)
    table_offset, data_offset = struct.unpack_from("<QQ", data, 112)

    if role > 2:
        raise FormatError(f"role {role}")
    if action_dim != ACTION_DIM:
        raise FormatError(f"action_dim {action_dim}")
    if not 1 <= hidden_layers <= 4:
        raise FormatError(f"hidden_layers {hidden_layers}")
    hidden = hidden_all[:hidden_layers]
    if any(w < 1 for w in hidden) or any(w != 0 for w in hidden_all[hidden_layers:]):
        raise FormatError(f"hidden {hidden_all} with hidden_layers {hidden_layers}")
    if d_model == 0 and heads != 0:
        raise FormatError("heads must be 0 when d_model is 0")
    if d_model > 0 and (heads < 1 or d_model % heads != 0):
        raise FormatError(f"heads {heads} does not divide d_model {d_model}")
    if not (np.all(np.isfinite(action_low)) and np.all(np.isfinite(action_high)) and np.all(action_low < action_high)):
        raise FormatError(f"action limits {action_low} .. {action_high}")
    if table_offset != HEADER_SIZE:
        raise FormatError(f"table_offset {table_offset}")
    if data_offset % ALIGN != 0 or data_offset < table_offset + ENTRY_SIZE * tensor_count:
        raise FormatError(f"data_offset {data_offset}")
    if any(data[128:256]):
        raise FormatError("reserved header bytes are not zero")

    # 5. the layout this script builds observations with (the layout hash is only reported)
    layout = (obs_dim, ego_dim, veh_dim, ped_dim, veh_tokens, ped_tokens)
    if layout != (OBS_DIM, EGO_DIM, VEH_DIM, PED_DIM, K_VEH, P_PED):
        raise FormatError(f"observation layout {layout} is not the one this script builds")

    wf = WeightFile(role, layout_hash, obs_dim, ego_dim, veh_dim, ped_dim, veh_tokens, ped_tokens,
                    action_dim, hidden, d_model, heads, action_low, action_high, {})

    # 6. tensor table
    if data_offset > file_size - 4:
        raise FormatError(f"data_offset {data_offset} past the end")
    expected = expected_shapes(wf)
    ranges = []
    for i in range(tensor_count):
        at = table_offset + ENTRY_SIZE * i
        raw_name = data[at : at + 32]
        name_bytes = raw_name.split(b"\0", 1)[0]
        if not name_bytes or len(name_bytes) > 31 or any(raw_name[len(name_bytes):]) or not name_bytes.isascii():
            raise FormatError(f"tensor entry {i}: bad name {raw_name!r}")
        name = name_bytes.decode("ascii")
        rank, dim0, dim1, reserved, offset, byte_len = struct.unpack_from("<IIIIQQ", data, at + 32)
        if rank not in (1, 2) or dim0 < 1 or (rank == 1 and dim1 != 0) or (rank == 2 and dim1 < 1) or reserved:
            raise FormatError(f"{name}: rank {rank}, dims [{dim0}, {dim1}]")
        shape = (dim0,) if rank == 1 else (dim0, dim1)
        if name not in expected:
            raise FormatError(f"unexpected tensor {name}")
        if name in wf.tensors:
            raise FormatError(f"tensor {name} twice")
        if shape != expected[name]:
            raise FormatError(f"{name}: shape {shape}, header implies {expected[name]}")
        if byte_len != 4 * math.prod(shape):
            raise FormatError(f"{name}: byte_len {byte_len}")
        if offset % ALIGN != 0 or offset < data_offset or offset + byte_len > file_size - 4:
            raise FormatError(f"{name}: offset {offset} out of bounds or misaligned")
        ranges.append((offset, offset + byte_len, name))
        tensor = np.frombuffer(data, "<f4", math.prod(shape), offset).reshape(shape).astype(np.float32)
        # 7. finite parameters
        if not np.all(np.isfinite(tensor)):
            raise FormatError(f"{name}: NaN or infinite parameter")
        wf.tensors[name] = tensor
    missing = sorted(set(expected) - set(wf.tensors))
    if missing:
        raise FormatError(f"missing tensors {missing}")
    ranges.sort()
    for (_, end_a, a), (start_b, _, b) in zip(ranges, ranges[1:]):
        if start_b < end_a:
            raise FormatError(f"tensors {a} and {b} overlap")
    return wf


# --- The network as an ONNX graph ----------------------------------------------------------------


class GraphBuilder:
    """Small helper around onnx.helper: numbered node names, initializers from numpy arrays."""

    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.inits: list[onnx.TensorProto] = []
        self.count = 0

    def const(self, name: str, value, dtype=np.float32) -> str:
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype=dtype), name))
        return name

    def op(self, op_type: str, inputs: list[str], **attrs) -> str:
        self.count += 1
        out = f"{op_type.lower()}_{self.count}"
        self.nodes.append(helper.make_node(op_type, inputs, [out], name=out, **attrs))
        return out

    def linear(self, x: str, w: np.ndarray, b: np.ndarray, name: str) -> str:
        """y = x Wᵀ + b for x of shape [B, in]: one Gemm."""
        return self.op("Gemm", [x, self.const(name + ".weight", w), self.const(name + ".bias", b)], transB=1)

    def linear_tokens(self, x: str, w: np.ndarray, b: np.ndarray, name: str) -> str:
        """y = x Wᵀ + b for x of shape [B, T, in]: MatMul with the transposed weight, then Add."""
        wt = self.const(name + ".weight_t", np.ascontiguousarray(w.T))
        return self.op("Add", [self.op("MatMul", [x, wt]), self.const(name + ".bias", b)])


def build_policy_model(wf: WeightFile) -> onnx.ModelProto:
    """The FORMAT.md forward pass. Input `obs` [B, 182]; output `action` [B, 2].

    The tokens and the mask are derived from `obs` inside the graph (as `rsu forward` does from the
    same flat observation), so both sides take the same input.
    """
    g = GraphBuilder()
    t = wf.tensors

    # MLP trunk
    z = "obs"
    for i in range(len(wf.hidden)):
        z = g.op("Relu", [g.linear(z, t[f"trunk.{i}.weight"], t[f"trunk.{i}.bias"], f"trunk.{i}")])

    d, heads = wf.d_model, wf.heads
    if d > 0:
        dh = d // heads
        # tokens: ego [B, 22], vehicles [B, 8, 17], pedestrians [B, 4, 6]
        ego = g.op("Gather", ["obs", g.const("ego_indices", EGO_INDICES, np.int64)], axis=1)
        veh = g.op("Slice", ["obs", g.const("veh_start", [VEH_AT], np.int64),
                             g.const("veh_end", [VEH_AT + VEH_DIM * K_VEH], np.int64),
                             g.const("axis_1", [1], np.int64)])
        veh = g.op("Reshape", [veh, g.const("veh_shape", [0, K_VEH, VEH_DIM], np.int64)])
        ped = g.op("Slice", ["obs", g.const("ped_start", [PED_AT], np.int64),
                             g.const("ped_end", [PED_AT + PED_DIM * P_PED], np.int64), "axis_1"])
        ped = g.op("Reshape", [ped, g.const("ped_shape", [0, P_PED, PED_DIM], np.int64)])

        # additive mask [B, 1, 1, 13]: 0 for the ego token and present slots, -1e9 for padding
        present = g.op("Gather", ["obs", g.const("present_indices", PRESENT_INDICES, np.int64)], axis=1)
        present = g.op("Greater", [present, g.const("half", 0.5)])
        slot_bias = g.op("Where", [present, g.const("zero", 0.0), g.const("mask_neg", MASK_NEG)])
        # the ego token, always present, goes first: pad one 0 in front along the token axis
        mask_bias = g.op("Pad", [slot_bias, g.const("ego_pad", [0, 1, 0, 0], np.int64), "zero"])
        mask_bias = g.op("Reshape", [mask_bias, g.const("mask_shape", [0, 1, 1, N_TOKENS], np.int64)])

        # per-type linear embedding, all tokens [B, 13, d]
        e_ego = g.linear(ego, t["embed.ego.weight"], t["embed.ego.bias"], "embed.ego")
        e_veh = g.linear_tokens(veh, t["embed.veh.weight"], t["embed.veh.bias"], "embed.veh")
        e_ped = g.linear_tokens(ped, t["embed.ped.weight"], t["embed.ped.bias"], "embed.ped")
        e_ego_token = g.op("Unsqueeze", [e_ego, "axis_1"])
        e_all = g.op("Concat", [e_ego_token, e_veh, e_ped], axis=1)

        # q from the ego token only: [B, H, 1, dh]; k: [B, H, dh, 13]; v: [B, H, 13, dh]
        q = g.linear(e_ego, t["attn.q.weight"], t["attn.q.bias"], "attn.q")
        q = g.op("Reshape", [q, g.const("q_shape", [0, heads, 1, dh], np.int64)])
        heads_shape = g.const("kv_shape", [0, N_TOKENS, heads, dh], np.int64)
        k = g.linear_tokens(e_all, t["attn.k.weight"], t["attn.k.bias"], "attn.k")
        k = g.op("Transpose", [g.op("Reshape", [k, heads_shape])], perm=[0, 2, 3, 1])
        v = g.linear_tokens(e_all, t["attn.v.weight"], t["attn.v.bias"], "attn.v")
        v = g.op("Transpose", [g.op("Reshape", [v, heads_shape])], perm=[0, 2, 1, 3])

        # scaled dot product, masked softmax over tokens, weighted sum of values
        scores = g.op("Mul", [g.op("MatMul", [q, k]), g.const("inv_sqrt_dh", 1.0 / math.sqrt(dh))])
        weights = g.op("Softmax", [g.op("Add", [scores, mask_bias])], axis=-1)
        u = g.op("MatMul", [weights, v])  # [B, H, 1, dh]
        u = g.op("Reshape", [u, g.const("u_shape", [0, d], np.int64)])  # concat of the heads

        # residual branch into the trunk output
        z = g.op("Add", [z, g.linear(u, t["attn.out.weight"], t["attn.out.bias"], "attn.out")])

    # tanh head and affine squash to [action_low, action_high]
    y = g.op("Tanh", [g.linear(z, t["head.weight"], t["head.bias"], "head")])
    half_range = g.const("half_range", (wf.action_high - wf.action_low) / 2)
    scaled = g.op("Mul", [g.op("Add", [y, g.const("one", 1.0)]), half_range])
    g.nodes.append(helper.make_node("Add", [scaled, g.const("action_low", wf.action_low)], ["action"], name="squash"))

    graph = helper.make_graph(
        g.nodes,
        "rsu_policy",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["B", OBS_DIM])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["B", ACTION_DIM])],
        g.inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="rsu-benches-peers")
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def build_identity_model() -> onnx.ModelProto:
    """A trivial graph with the same input, to measure the cost of one `sess.run` call itself."""
    graph = helper.make_graph(
        [helper.make_node("Identity", ["obs"], ["action"])],
        "identity",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["B", OBS_DIM])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["B", OBS_DIM])],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model


def make_session(model: onnx.ModelProto) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(model.SerializeToString(), opts, providers=["CPUExecutionProvider"])


# --- Observations --------------------------------------------------------------------------------


def random_observations(n: int, seed: int = 0) -> np.ndarray:
    """Uniform values in [-1.5, 1.5]; the nearest `n_veh` / `n_ped` slots present, the rest zero."""
    rng = np.random.default_rng(seed)
    obs = rng.uniform(-1.5, 1.5, size=(n, OBS_DIM)).astype(np.float32)
    n_veh = rng.integers(0, K_VEH + 1, size=n)
    n_ped = rng.integers(0, P_PED + 1, size=n)
    for i in range(n):
        for k in range(K_VEH):
            at = VEH_AT + VEH_DIM * k
            if k < n_veh[i]:
                obs[i, at] = 1.0
            else:
                obs[i, at : at + VEH_DIM] = 0.0
        for p in range(P_PED):
            at = PED_AT + PED_DIM * p
            if p < n_ped[i]:
                obs[i, at] = 1.0
            else:
                obs[i, at : at + PED_DIM] = 0.0
    return obs


# --- Running and timing --------------------------------------------------------------------------


def rsu_forward(rsu: str, weights: str, obs_path: str, out_path: str, *extra: str) -> str:
    cmd = [rsu, "forward", "--weights", weights, "--obs", obs_path, "--out", out_path, *extra]
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0:
        sys.exit(f"error: {' '.join(cmd)} failed ({result.returncode}): {result.stderr.strip()}")
    return result.stdout


def rsu_timing(rsu: str, weights: str, obs_path: str, out_path: str, iters: int, batch: int) -> dict:
    stdout = rsu_forward(rsu, weights, obs_path, out_path, "--time-iters", str(iters), "--batch", str(batch))
    lines = [line for line in stdout.splitlines() if line.startswith("{")]
    if not lines:
        sys.exit(f"error: rsu forward printed no JSON timing line: {stdout!r}")
    return json.loads(lines[-1])


def time_session(sess: ort.InferenceSession, obs: np.ndarray, batch: int, iters: int, warmup: int) -> dict:
    """Time `sess.run` on consecutive groups of `batch` observations, cycling; p50/p99/mean in µs."""
    groups = [{"obs": np.ascontiguousarray(obs[i : i + batch])} for i in range(0, len(obs) - batch + 1, batch)]
    run = sess.run
    for i in range(warmup):
        run(None, groups[i % len(groups)])
    samples = np.empty(iters, dtype=np.int64)
    clock = time.perf_counter_ns
    for i in range(iters):
        feed = groups[i % len(groups)]
        t0 = clock()
        run(None, feed)
        samples[i] = clock() - t0
    us = samples / 1000.0
    return {
        "batch": batch,
        "iters": iters,
        "p50_us": float(np.percentile(us, 50)),
        "p99_us": float(np.percentile(us, 99)),
        "mean_us": float(us.mean()),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("weights", help="the .rsuw file")
    parser.add_argument("--rsu", default=os.environ.get("RSU_BIN", "rsu"), help="the rsu binary")
    parser.add_argument("--samples", type=int, default=2000, help="random observations (default 2000)")
    parser.add_argument("--iters", type=int, default=20000, help="timed calls per measurement (default 20000)")
    parser.add_argument("--warmup", type=int, default=500, help="untimed ORT calls first (default 500)")
    parser.add_argument("--tolerance", type=float, default=1e-4, help="max abs action difference (default 1e-4)")
    args = parser.parse_args()

    wf = read_rsuw(args.weights)
    arch = f"hidden {wf.hidden}, d_model {wf.d_model}, heads {wf.heads}"
    print(f"weights: {args.weights} (role {wf.role}, {arch}, layout hash {wf.layout_hash:#018x})")

    model = build_policy_model(wf)
    sess = make_session(model)
    identity = make_session(build_identity_model())
    obs = random_observations(args.samples, seed=0)

    with tempfile.TemporaryDirectory(prefix="rsu-peers-") as tmp:
        obs_path = os.path.join(tmp, "obs.f32")
        out_path = os.path.join(tmp, "actions.f32")
        obs.astype("<f4").tofile(obs_path)

        # correctness
        rsu_forward(args.rsu, args.weights, obs_path, out_path)
        ours = np.fromfile(out_path, dtype="<f4").reshape(-1, ACTION_DIM)
        (theirs,) = sess.run(None, {"obs": obs})
        if ours.shape != theirs.shape:
            print(f"FAIL: rsu gave {ours.shape[0]} actions for {len(obs)} observations")
            return 1
        max_diff = float(np.max(np.abs(ours.astype(np.float64) - theirs.astype(np.float64))))
        agree = max_diff <= args.tolerance
        print(f"actions: {len(obs)} observations, max |rsu - onnxruntime| = {max_diff:.3g} "
              f"({'OK' if agree else 'FAIL'}, tolerance {args.tolerance:g})")
        if not agree:
            return 1

        # timing, same run
        results = {}
        for batch in (1, 3):
            results[batch] = {
                "ort": time_session(sess, obs, batch, args.iters, args.warmup),
                "ours": rsu_timing(args.rsu, args.weights, obs_path, out_path, args.iters, batch),
            }
        overhead = time_session(identity, obs, 1, args.iters, args.warmup)

    kernel = results[1]["ours"]["kernel"]
    print()
    print(f"onnxruntime {ort.__version__} (CPU, 1 thread, ORT_ENABLE_ALL) vs rsu (kernel {kernel}); "
          f"{args.iters} timed calls each, µs")
    print(f"ORT trivial Identity graph, 1 sample (per-call overhead): p50 {overhead['p50_us']:.2f}, "
          f"p99 {overhead['p99_us']:.2f}")
    print()
    header = f"{'':<14}{'ORT p50':>9}{'ORT p99':>9}{'ours p50':>10}{'ours p99':>10}{'ORT/ours':>10}{'(ORT-ovh)/ours':>16}"
    print(header)
    print("-" * len(header))
    for batch, label in ((1, "single sample"), (3, "batch of 3")):
        r_ort, r_ours = results[batch]["ort"], results[batch]["ours"]
        ratio = r_ort["p50_us"] / r_ours["p50_us"]
        ratio_net = (r_ort["p50_us"] - overhead["p50_us"]) / r_ours["p50_us"]
        results[batch]["ratio_p50"] = ratio
        results[batch]["ratio_p50_minus_overhead"] = ratio_net
        print(f"{label:<14}{r_ort['p50_us']:>9.2f}{r_ort['p99_us']:>9.2f}{r_ours['p50_us']:>10.2f}"
              f"{r_ours['p99_us']:>10.2f}{ratio:>9.1f}x{ratio_net:>15.1f}x")
    print()

    summary = {
        "onnxruntime": ort.__version__,
        "kernel": kernel,
        "weights": {"hidden": wf.hidden, "d_model": wf.d_model, "heads": wf.heads},
        "samples": len(obs),
        "max_abs_diff": max_diff,
        "ort_identity_overhead": overhead,
        "single": results[1],
        "batch3": results[3],
    }
    print(json.dumps(summary, separators=(",", ":")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
