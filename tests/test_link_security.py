"""Authenticated frames and hostile input on the wire: keys, signatures, and garbage mid-run.
(An unauthenticated run says so: test_runtime_end_to_end.)"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from evaluation.pair import NodeProcess, free_port, run_pairs
from protocol.auth import BAD_SIGNATURE, UNKNOWN_KEY, UNSIGNED, AuthError, Signer, Verifier, generate_keypair
from scenarios.resolve import resolve_scene

SCENE = "occluded-crossing@6s"   # the scene's first seconds: what these runs check needs no more


@pytest.fixture(scope="module")
def keys(tmp_path_factory):
    out = tmp_path_factory.mktemp("keys")
    done = subprocess.run([sys.executable, "-m", "protocol", "keygen", "--out", str(out / "rsu")],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    generate_keypair(out / "other")
    return out


def test_keygen_writes_a_private_key_only_its_owner_reads(keys):
    assert (keys / "rsu" / "infra.key").stat().st_mode & 0o777 == 0o600
    again = subprocess.run([sys.executable, "-m", "protocol", "keygen", "--out", str(keys / "rsu")],
                           capture_output=True, text=True, timeout=60)
    assert again.returncode != 0 and "already holds" in again.stderr


def test_signatures_are_checked(keys):
    signer = Signer(keys / "rsu" / "infra.key")
    trusted = Verifier([keys / "rsu" / "infra.pub"])
    attachment = signer.attachment(b"frame")
    trusted.verify(b"frame", attachment)
    for payload, att, reason in ((b"framE", attachment, BAD_SIGNATURE), (b"frame", None, UNSIGNED),
                                 (b"frame", attachment[:-1], UNSIGNED)):
        with pytest.raises(AuthError) as refused:
            trusted.verify(payload, att)
        assert refused.value.reason == reason
    with pytest.raises(AuthError) as refused:
        Verifier([keys / "other" / "infra.pub"]).verify(b"frame", attachment)
    assert refused.value.reason == UNKNOWN_KEY


def test_a_bad_key_file_is_named(tmp_path):
    (tmp_path / "broken.pub").write_text("not a key")
    with pytest.raises(ValueError, match="broken.pub"):
        Verifier([tmp_path / "broken.pub"])
    with pytest.raises(ValueError, match="missing.key"):
        Signer(tmp_path / "missing.key")


@pytest.fixture(scope="module")
def runs(keys, tmp_path_factory):
    """The signed runs, two at a time (lockstep: the same results as alone): trusted, trusting
    another key, and trusted while a hostile peer publishes garbage on the same keys."""
    out = tmp_path_factory.mktemp("signed")
    resolve_scene(SCENE)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    garbage = NodeProcess([sys.executable, str(Path(__file__).with_name("garbage_publisher.py")), endpoint,
                           SCENE, "120"], env=env)
    signing = ["--key", str(keys / "rsu" / "infra.key")]
    trusting = {who: ["--trust", str(keys / who / "infra.pub")] for who in ("rsu", "other")}
    try:
        garbage.wait_for("listening", 60.0)
        return run_pairs({name: {"scene": SCENE, "out_dir": out, "tag": name, "infra_args": signing, "vehicle_args": v}
                          for name, v in (("garbage", [*trusting["rsu"], "--connect", endpoint]),  # while it publishes
                                          ("signed", trusting["rsu"]), ("untrusted", trusting["other"]))})
    finally:
        garbage.stop()


def test_a_signed_run_is_authenticated_and_loses_nothing(runs):
    signed = runs["signed"]
    v = signed.vehicle
    assert v.link.authenticated and signed.infra.signed
    assert v.wire.messages_rejected == {} and v.wire.messages_received == signed.infra.messages_sent
    assert v.frames.with_infra > v.frames.vehicle * 5 // 6


def test_frames_signed_by_an_untrusted_key_never_enter_fusion(runs):
    run = runs["untrusted"]
    v = run.vehicle
    assert v.frames.with_infra == 0
    assert set(v.wire.messages_rejected) == {UNKNOWN_KEY}
    assert v.wire.messages_rejected[UNKNOWN_KEY] == run.infra.messages_sent + run.infra.ticks_sent + 1
    assert "unknown_key" in run.vehicle_log


def test_garbage_on_the_infrastructure_keys_changes_nothing_and_is_counted(runs):
    """A hostile peer publishes garbage on the same keys while an authenticated run goes on."""
    v, clean = runs["garbage"].vehicle, runs["signed"].vehicle
    assert v.metrics == clean.metrics and v.frames == clean.frames
    rejected = v.wire.messages_rejected
    assert rejected.get(UNSIGNED, 0) > 50 and set(rejected) == {UNSIGNED}  # refused before anything is parsed
