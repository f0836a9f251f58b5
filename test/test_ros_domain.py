"""
One ROS_DOMAIN_ID per run: tools/ros_domain.py locks a domain for as long as a run lasts.

Checked with real ``flock`` locks: this test run holds its own domain (conftest), another
process cannot take it, two acquisitions never share an id, closing the lock frees it, and
a full range is a clear error.
"""

import os
import subprocess
import sys

import conftest
import pytest
import ros_domain


def test_this_run_holds_its_domain_and_another_process_cannot_take_it():
    assert os.environ['ROS_DOMAIN_ID'] == str(conftest.DOMAIN_ID)
    assert ros_domain.LOW <= conftest.DOMAIN_ID <= ros_domain.HIGH
    # A second process asking for exactly this domain gets none.
    code = ('import sys; sys.path.insert(0, {!r}); import ros_domain\n'
            'try:\n'
            '    ros_domain.acquire({d}, {d})\n'
            'except RuntimeError as err:\n'
            '    print(err); sys.exit(3)\n').format(
        str(conftest.ROOT / 'tools'), d=conftest.DOMAIN_ID)
    result = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 3, result.stdout + result.stderr
    assert 'in use by another run' in result.stdout


def test_two_runs_never_share_an_id_and_closing_frees_it():
    start = conftest.DOMAIN_ID + 1 - ros_domain.LOW    # next to ours: collide on purpose
    first, lock1 = ros_domain.acquire(start=start)
    second, lock2 = ros_domain.acquire(start=start)
    try:
        assert len({first, second, conftest.DOMAIN_ID}) == 3
        os.close(lock1)
        lock1 = None
        third, lock3 = ros_domain.acquire(start=start)
        os.close(lock3)
        assert third == first
    finally:
        for fd in (lock1, lock2):
            if fd is not None:
                os.close(fd)


def test_ids_stay_below_the_ephemeral_ports():
    # Fast DDS ports are 7400 + 250 d + offsets (up to 7400 + 250 d + 11 for a few
    # participants); Linux hands out ephemeral ports from 32768.
    assert ros_domain.LOW == 1 and 7400 + 250 * ros_domain.HIGH + 11 < 32768


def test_another_users_directory_falls_back_to_a_private_one(tmp_path, monkeypatch):
    # A shared directory this user cannot write (here: a file in its place) is skipped.
    monkeypatch.setattr(ros_domain.tempfile, 'gettempdir', lambda: str(tmp_path))
    (tmp_path / 't3mpc_ros-domains').write_text('not a directory')
    domain, fd = ros_domain.acquire(start=0)
    try:
        assert domain == ros_domain.LOW
        assert (tmp_path / 't3mpc_ros-domains-{}'.format(os.getuid()) /
                '{}.lock'.format(domain)).exists()
    finally:
        os.close(fd)


def test_a_full_range_is_a_clear_error():
    with pytest.raises(RuntimeError, match=r'every ROS_DOMAIN_ID in {0}\.\.{0} is in use'
                       .format(conftest.DOMAIN_ID)):
        ros_domain.acquire(conftest.DOMAIN_ID, conftest.DOMAIN_ID)
