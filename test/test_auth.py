"""Message authentication: tags per link, keystores, and what is rejected."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from bess_dist_ctrl.ros.keys import create
from bess_msgs_py import cdr, topics
from bess_msgs_py.auth import Authenticator, keystore_file
from bess_msgs_py.errors import ConfigError, MessageRejected
from bess_msgs_py.messages import Multipliers, Setpoint
from grid_sim_node.zones import feeder_links

SETPOINT_25 = topics.setpoint(25)


@pytest.fixture()
def keys(tmp_path, cfg):
    directory = tmp_path / "keys"
    run_id = create(directory, cfg)
    return directory, run_id


def _signed(auth: Authenticator, topic: str, message, receivers) -> bytes:
    return auth.sign(topic, *message.dims_and_data(), receivers)


def test_each_node_holds_only_the_keys_of_its_own_links(keys, cfg):
    directory, _ = keys
    links = feeder_links(cfg)
    assert ("grid_sim", "bess_ctrl_25") in links and ("bess_ctrl_16", "bess_ctrl_21") in links
    assert ("bess_ctrl_9", "bess_ctrl_33") not in links and ("bess_ctrl_33", "bess_ctrl_9") not in links
    zone16 = Authenticator.load(directory, "bess_ctrl_16")
    assert set(zone16.keys) == {"grid_sim", "bess_ctrl_10", "bess_ctrl_21"}
    assert set(Authenticator.load(directory, "grid_sim").keys) == {f"bess_ctrl_{b}" for b in cfg.bess.nodes} | {
        "central_ctrl"}
    assert oct(keystore_file(directory, "grid_sim").stat().st_mode & 0o777) == "0o600"
    assert oct(directory.stat().st_mode & 0o777) == "0o700"


def test_a_genuine_tag_verifies_and_the_message_stays_a_standard_float64_multi_array(keys):
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray

    directory, _ = keys
    zone, plant = Authenticator.load(directory, "bess_ctrl_25"), Authenticator.load(directory, "grid_sim")
    sp = Setpoint(3, 4, 180.004, -0.2, 0.05, 1e-6, 2e-4)
    raw = _signed(zone, SETPOINT_25, sp, ["grid_sim"])
    plant.verify(SETPOINT_25, raw, "bess_ctrl_25")
    assert Setpoint.from_msg(raw, SETPOINT_25) == sp  # the decoder leaves the tags out
    msg = deserialize_message(raw, Float64MultiArray)  # any ROS tool reads it
    assert msg.layout.dim[-1].label.startswith("mac:grid_sim:") and msg.layout.dim[-1].size == 0
    # the CDR decoder's cache keeps each message's own tag, a dimension of size and stride 0
    other = _signed(zone, SETPOINT_25, Setpoint(3, 5, 180.005, -0.2, 0.05, 1e-6, 2e-4), ["grid_sim"])
    assert cdr.decode(raw).dims[-1] != cdr.decode(other).dims[-1]
    label, size, stride = cdr.decode(memoryview(other)).dims[-1]
    assert label.startswith("mac:grid_sim:") and label != msg.layout.dim[-1].label and (size, stride) == (0, 0)
    # a digit corrupted into a non-ASCII byte on a known layout: the plain decoder shows it replaced, the check refuses
    broken = bytearray(other)
    digits = cdr.decode(other).dims[-1][0][-cdr.TAG_VARIABLE:]
    broken[broken.index(digits.encode())] = 0xE9
    assert cdr.decode(bytes(broken)).dims[-1][0].endswith("\ufffd" + digits[1:])
    with pytest.raises(MessageRejected, match="does not verify"):
        plant.verify(SETPOINT_25, bytes(broken), "bess_ctrl_25")
    plant.verify(SETPOINT_25, other, "bess_ctrl_25")
    plant.verify(SETPOINT_25, raw, "bess_ctrl_25")


def test_the_tag_is_keyed_blake2b_of_run_topic_layout_and_data_whatever_was_signed_before(keys):
    """Known answer, computed here from the documented cover (run id, topic, the data blocks' labels and sizes,
    the float64 data) under the link's key from the key file; the hash state a node keeps per topic and layout
    follows a change of layout on the topic, and a tag for one topic does not verify on another."""
    import hashlib
    import json

    directory, run_id = keys
    zone, plant = Authenticator.load(directory, "bess_ctrl_21"), Authenticator.load(directory, "grid_sim")
    key = bytes.fromhex(json.loads(keystore_file(directory, "bess_ctrl_21").read_text())["keys"]["grid_sim"])
    topic = topics.multipliers(21)
    for message in (Multipliers(2, 7, 3.5, [20, 21], [0.1, -0.2], [0.3, 0.0]),
                    Multipliers(2, 8, 3.6, [20, 21, 22], [0.1, -0.2, 0.5], [0.3, 0.0, 0.25]),  # another layout
                    Multipliers(2, 9, 3.7, [20, 21], [0.4, -0.2], [0.3, 0.1])):  # the first one's again
        dims, data = message.dims_and_data()
        layout = "\x1f".join(f"{label}:{size}" for label, size, _ in dims)
        cover = b"\x00".join((run_id.encode(), topic.encode(), layout.encode(), b"")) + data.astype("<f8").tobytes()
        expected = hashlib.blake2b(cover, key=key, digest_size=16).hexdigest()  # 128-bit tags (docs/security.md)
        raw = zone.sign(topic, dims, data, ["grid_sim"])
        label = cdr.decode(raw).dims[-1][0]
        assert label == f"mac:grid_sim:{run_id}:{expected}"
        assert plant.verify(topic, raw, "bess_ctrl_21").dims == dims
        with pytest.raises(MessageRejected, match="does not verify"):
            plant.verify(topics.multipliers(16), raw, "bess_ctrl_21")


def test_signing_follows_a_change_of_receivers_or_layout_on_one_topic_byte_for_byte(keys):
    """The signer keeps each topic's frame and header states; whatever changes from one packet to the next (the
    receivers, their order, the layout, the number of values), the bytes are those of the plain encoder for the
    same Float64MultiArray with the tags as trailing dims (rclpy reads them: they are its serialisation but for
    padding bytes, which rclpy leaves as they were in its buffer), and every receiver verifies its own tag."""
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray

    directory, run_id = keys
    zone = Authenticator.load(directory, "bess_ctrl_16")
    peers = {n: Authenticator.load(directory, n) for n in ("bess_ctrl_10", "bess_ctrl_21", "grid_sim")}
    topic = topics.multipliers(16)
    small = Multipliers(2, 7, 3.5, [20, 21], [0.1, -0.2], [0.3, 0.0])
    large = Multipliers(2, 8, 3.6, [20, 21, 22], [0.1, -0.2, 0.5], [0.3, 0.0, 0.25])
    for message, receivers in ((small, ("bess_ctrl_10", "bess_ctrl_21")), (small, ["bess_ctrl_21"]),
                               (small, ("bess_ctrl_21", "bess_ctrl_10")), (large, ("bess_ctrl_21", "bess_ctrl_10")),
                               (large, ("bess_ctrl_10", "bess_ctrl_21", "grid_sim")), (small, ["bess_ctrl_10"])):
        dims, data = message.dims_and_data()
        raw = zone.sign(topic, dims, data, receivers)
        labels = [label for label, _, _ in cdr.decode(raw).dims[len(dims):]]
        assert [label.split(":")[1] for label in labels] == list(receivers)
        assert raw == cdr.encode((*dims, *((label, 0, 0) for label in labels)), data)
        msg = deserialize_message(raw, Float64MultiArray)
        assert [(d.label, d.size, d.stride) for d in msg.layout.dim] == [*dims, *((label, 0, 0) for label in labels)]
        assert list(msg.data) == data.tolist()
        for receiver in receivers:
            assert peers[receiver].verify(topic, raw, "bess_ctrl_16").dims == dims
            digits = zone._tag(receiver, topic, dims, data.astype("<f8")).decode()
            assert f"mac:{receiver}:{run_id}:{digits}" in labels
    # nobody to tag it for (a zone without neighbours): the plain bytes
    assert zone.sign(topic, *small.dims_and_data(), ()) == small.to_cdr()
    # raw calls: another layout with as many values, then the same dims with data of another length (a
    # Float64MultiArray does not tie the two together; the bytes still carry what was given)
    first = (("meta:period,iteration,stamp_s", 3, 3), ("a:pu", 2, 2), ("b:pu", 4, 4))
    second = (("meta:period,iteration,stamp_s", 3, 3), ("a:pu", 4, 4), ("b:pu", 2, 2))
    for dims, data in ((first, np.arange(9.0)), (second, np.arange(9.0)), (second, np.arange(5.0))):
        raw = zone.sign(topic, dims, data, ["bess_ctrl_10"])
        view = peers["bess_ctrl_10"].verify(topic, raw, "bess_ctrl_16")
        assert view.dims == dims and view.data.tolist() == data.tolist()


def test_forged_unsigned_wrongly_keyed_replayed_and_impersonating_packets_are_rejected(keys, cfg, tmp_path):
    directory, _ = keys
    plant = Authenticator.load(directory, "grid_sim")
    zone25 = Authenticator.load(directory, "bess_ctrl_25")
    sp = Setpoint(3, 4, 180.004, 0.2, 0.0, 0.0, 0.0)
    cases = {}
    cases["unsigned"] = sp.to_cdr()
    raw = bytearray(_signed(zone25, SETPOINT_25, sp, ["grid_sim"]))
    raw[-8:] = np.float64(-0.2).tobytes()  # the last value (the residual) altered on the way
    cases["altered"] = bytes(raw)
    other_dir = tmp_path / "stranger"
    create(other_dir, cfg, run_id=plant.run_id)  # a stranger's keys, even with the right run id
    cases["wrongly keyed"] = _signed(Authenticator.load(other_dir, "bess_ctrl_25"), SETPOINT_25, sp, ["grid_sim"])
    earlier = tmp_path / "earlier_run"
    create(earlier, cfg)  # a packet recorded in an earlier run, with that run's keys
    cases["replayed"] = _signed(Authenticator.load(earlier, "bess_ctrl_25"), SETPOINT_25, sp, ["grid_sim"])
    # bess_ctrl_16 signs a setpoint for BESS 25 with its own link to the plant: it cannot pose as 25
    cases["impersonating"] = _signed(Authenticator.load(directory, "bess_ctrl_16"), SETPOINT_25, sp, ["grid_sim"])
    cases["other topic"] = _signed(zone25, topics.setpoint(27), sp, ["grid_sim"])  # moved to another topic
    cases["truncated"] = _signed(zone25, SETPOINT_25, sp, ["grid_sim"])[:20]
    reasons = {}
    for name, packet in cases.items():
        # twice: the second time the decoder knows the packet's layout (its plan), and takes the fast path
        for attempt in (packet, bytes(packet)):
            with pytest.raises(MessageRejected) as err:
                plant.verify(SETPOINT_25, attempt, "bess_ctrl_25")
            assert err.value.topic == SETPOINT_25
            reasons.setdefault(name, err.value.reason)
            assert err.value.reason == reasons[name], name
    assert "no tag" in reasons["unsigned"] and "from run" in reasons["replayed"]
    assert reasons["truncated"].startswith("not a serialised Float64MultiArray: ")
    assert reasons["replayed"].startswith(f"from run {Authenticator.load(earlier, 'bess_ctrl_25').run_id}, ")
    assert all("does not verify" in reasons[n] for n in ("altered", "wrongly keyed", "impersonating", "other topic"))
    # neighbour packets likewise: 10 cannot forge 21's multipliers to 16
    zone16 = Authenticator.load(directory, "bess_ctrl_16")
    mm = Multipliers(3, 4, 0.0, [19], np.zeros(1), np.zeros(1))
    forged = _signed(Authenticator.load(directory, "bess_ctrl_10"), topics.multipliers(21), mm, ["bess_ctrl_16"])
    with pytest.raises(MessageRejected):
        zone16.verify(topics.multipliers(21), forged, "bess_ctrl_21")
    genuine = _signed(Authenticator.load(directory, "bess_ctrl_21"), topics.multipliers(21), mm, ["bess_ctrl_16"])
    zone16.verify(topics.multipliers(21), genuine, "bess_ctrl_21")
    # a tag for this node and run, but from a node it has no link to: named as such
    with pytest.raises(MessageRejected, match="no key for the link bess_ctrl_33 -> bess_ctrl_16") as err:
        zone16.verify(topics.multipliers(21), genuine, "bess_ctrl_33")
    assert err.value.topic == topics.multipliers(21)
    # what a subscription may hand over besides bytes: the same packet as a bytearray or a memoryview
    for view in (bytearray(genuine), memoryview(genuine)):
        data = zone16.verify(topics.multipliers(21), view, "bess_ctrl_21").data
        assert data.tolist() == mm.dims_and_data()[1].tolist()


def test_a_key_file_others_can_read_or_a_missing_one_is_refused_naming_the_file(keys):
    """Every bad key file is a ConfigError naming the file, the field and what was expected."""
    import json

    directory, _ = keys
    path = keystore_file(directory, "grid_sim")
    os.chmod(path, 0o644)
    with pytest.raises(ConfigError) as err:
        Authenticator.load(directory, "grid_sim")
    assert (err.value.file, err.value.field) == (str(path), "keystore")
    assert "readable by others (mode 644); expected 600 (chmod 600)" in str(err.value)
    os.chmod(path, 0o600)
    with pytest.raises(ConfigError) as err:
        Authenticator.load(directory, "bess_ctrl_99")
    assert (err.value.file, err.value.field) == (str(keystore_file(directory, "bess_ctrl_99")), "keystore")
    assert "cannot read this node's key file" in str(err.value)
    tree = json.loads(path.read_text())
    bad = {"not JSON": ("{", "keystore", "expected {node, run_id, keys: {peer: hex}}"),
           "no keys": (json.dumps({"node": "grid_sim", "run_id": "r"}), "keystore", "expected {node, run_id"),
           "another node's": (json.dumps({**tree, "node": "bess_ctrl_9"}), "keystore.node",
                              "expected the keys of grid_sim, got bess_ctrl_9"),
           "a short key": (json.dumps({**tree, "keys": {"bess_ctrl_9": "ab" * 16}}), "keystore.keys",
                           "expected 32-byte keys")}
    for name, (text, field, expected) in bad.items():
        path.write_text(text)
        with pytest.raises(ConfigError) as err:
            Authenticator.load(directory, "grid_sim")
        assert (err.value.file, err.value.field) == (str(path), field), name
        assert expected in str(err.value), name
    zone = Authenticator.load(directory, "bess_ctrl_9")
    with pytest.raises(ConfigError, match=r"bess_ctrl_9 has no key for its link\(s\) to \['bess_ctrl_33'\]") as err:
        zone.require(["bess_ctrl_33", "grid_sim"], str(directory))
    assert (err.value.file, err.value.field) == (str(directory), "keystore")
    zone.require(["grid_sim", "bess_ctrl_10"], str(directory))  # its own links: nothing missing


def test_keys_cli_creates_a_keystore_and_refuses_to_overwrite(tmp_path):
    from ros_helpers import ROOT

    out = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.keys", "create", str(tmp_path / "ks")], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and keystore_file(tmp_path / "ks", "grid_sim").is_file(), out.stderr
    again = subprocess.run([sys.executable, "-m", "bess_dist_ctrl.keys", "create", str(tmp_path / "ks")], cwd=ROOT,
                           capture_output=True, text=True, timeout=60)
    assert again.returncode == 2 and "not empty" in again.stderr


def test_every_corrupted_byte_of_a_packet_is_a_rejection_or_harmless_never_a_crash(keys):
    """The fault relay's corrupt scenario found two crashes: a flipped byte inside a tag made it non-ASCII and
    hmac.compare_digest raised TypeError (the plant died), and a flipped block size made the decoder allocate
    gigabytes (the node was OOM-killed). Flip every byte of a signed and of an unsigned packet, one at a time,
    to several values, under an address-space limit of 1 GiB more than now: each is rejected
    (MessageRejected) or decodes to the very message sent (a flip in padding)."""
    import random
    import resource

    directory, _ = keys
    zone, plant = Authenticator.load(directory, "bess_ctrl_25"), Authenticator.load(directory, "grid_sim")
    sp = Setpoint(3, 4, 180.004, -0.2, 0.05, 1e-6, 2e-4)
    signed, plain = _signed(zone, SETPOINT_25, sp, ["grid_sim"]), sp.to_cdr()
    rng = random.Random(5)
    rejected = {True: 0, False: 0}
    vm_kb = int(next(ln for ln in open("/proc/self/status") if ln.startswith("VmSize")).split()[1])
    old = resource.getrlimit(resource.RLIMIT_AS)
    resource.setrlimit(resource.RLIMIT_AS, (vm_kb * 1024 + 2**30, old[1]))
    try:
        for raw, authenticated in ((signed, True), (plain, False)):
            for i in range(len(raw)):
                for value in {raw[i] ^ 0xFF, rng.randrange(256), 0xC3, 0x80} - {raw[i]}:
                    bad = bytearray(raw)
                    bad[i] = value
                    try:
                        got = Setpoint.from_msg(plant.verify(SETPOINT_25, bytes(bad), "bess_ctrl_25")
                                                if authenticated else bytes(bad), SETPOINT_25)
                    except MessageRejected:
                        rejected[authenticated] += 1
                        continue
                    if authenticated:
                        assert got == sp, (i, value)  # what verifies is what was sent
    finally:
        resource.setrlimit(resource.RLIMIT_AS, old)
    assert rejected[True] > 3 * len(signed) and rejected[False] > len(plain)  # the flips were seen
