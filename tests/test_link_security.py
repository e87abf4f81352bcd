"""Authenticated frames and hostile input on the wire: keys, signatures, and garbage mid-run.
(An unauthenticated run says so: test_runtime_end_to_end.)"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from evaluation.pair import NodeProcess, free_port, run_pair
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
def signed(keys, tmp_path_factory):
    out = tmp_path_factory.mktemp("signed")
    resolve_scene(SCENE)
    return run_pair(SCENE, out, infra_args=["--key", str(keys / "rsu" / "infra.key")],
                    vehicle_args=["--trust", str(keys / "rsu" / "infra.pub")], tag="signed")


def test_a_signed_run_is_authenticated_and_loses_nothing(signed):
    v = signed.vehicle
    assert v["link"]["authenticated"] and signed.infra["signed"]
    assert v["wire"]["messages_rejected"] == {} and v["wire"]["messages_received"] == signed.infra["messages_sent"]
    assert v["frames"]["with_infra"] > v["frames"]["vehicle"] * 5 // 6


def test_frames_signed_by_an_untrusted_key_never_enter_fusion(keys, signed, tmp_path):
    run = run_pair(SCENE, tmp_path, infra_args=["--key", str(keys / "rsu" / "infra.key")],
                   vehicle_args=["--trust", str(keys / "other" / "infra.pub")])
    v = run.vehicle
    assert v["frames"]["with_infra"] == 0
    assert set(v["wire"]["messages_rejected"]) == {UNKNOWN_KEY}
    assert v["wire"]["messages_rejected"][UNKNOWN_KEY] == run.infra["messages_sent"] + run.infra["ticks_sent"] + 1
    assert "unknown_key" in run.vehicle_log


def test_garbage_on_the_infrastructure_keys_changes_nothing_and_is_counted(keys, signed, tmp_path):
    """A hostile peer publishes garbage on the same keys while an authenticated run goes on."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).parents[1])}
    garbage = NodeProcess([sys.executable, str(Path(__file__).with_name("garbage_publisher.py")), endpoint,
                           SCENE, "20"], env=env)
    try:
        garbage.wait_for("listening", 60.0)
        run = run_pair(SCENE, tmp_path, infra_args=["--key", str(keys / "rsu" / "infra.key")],
                       vehicle_args=["--trust", str(keys / "rsu" / "infra.pub"), "--connect", endpoint], tag="garbage")
    finally:
        garbage.stop()
    v, clean = run.vehicle, signed.vehicle
    assert v["metrics"] == clean["metrics"] and v["frames"] == clean["frames"]
    rejected = v["wire"]["messages_rejected"]
    assert rejected.get(UNSIGNED, 0) > 50 and set(rejected) == {UNSIGNED}  # refused before anything is parsed
