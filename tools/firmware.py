#!/usr/bin/env python3
"""
Build the robot-side C library (firmware/t3link) for the host, or measure it for the AVR.

Usage::

    python3 tools/firmware.py build OUT_DIR [--sanitize]   # host programs, system cc
    python3 tools/firmware.py avr-size [--rf24 DIR]        # flash and RAM on ATmega328P
    python3 tools/firmware.py cycles [--json PATH]         # CPU cycles on a 16 MHz ATmega328P
    python3 tools/firmware.py key-header KEY_FILE OUT.h     # the robot sketch's key
    python3 tools/firmware.py sim-build KEY_FILE OUT_DIR    # the simulated chip (t3sim)

``build`` compiles firmware/t3link (its C: the AVR assembly is for the chip only) with the
host programs of firmware/host (t3link_cli, t3robot_host with firmware/plant, t3link_fuzz)
at ``-std=c99 -Wall -Wextra -Werror -pedantic``, with AddressSanitizer and UBSan when asked;
the tests (test/test_firmware.py) call :func:`build`.  The compiler is ``$CC``, else the
first of cc, gcc, clang on PATH.

``avr-size`` compiles the library and firmware/avr/robot_main.c (the bare-metal robot
firmware of the simulated chip: the t3_robot loop on UART0, a throw-away key) with avr-gcc
for the ATmega328P (-Os, unused sections dropped) and prints flash (text + data), static RAM
(data + bss) and the stack of the deepest call chain (from -fstack-usage).  Install the
tool chain first: ``apt-get install -y gcc-avr avr-libc binutils-avr``.  With ``--rf24 DIR``
(an RF24 library checkout, e.g. ~/Arduino/libraries/RF24) it also builds the two sketches
of firmware/arduino for the Uno with arduino-builder, as the Arduino IDE does, with the
Arduino AVR core (``apt-get install -y arduino-core-avr arduino-builder``, or ``--arduino
DIR``) and a throw-away key, and prints their flash and static RAM.

``cycles`` compiles the library and firmware/avr/cycles.c (the robot's loop, t3_robot.h, over
a simulated NRF24L01) for the ATmega328P and runs it in simavr at 16 MHz, once per scenario
(clean traffic; floods of forged SYNC, stale and malformed frames at the radio's full
rate; a trickle of forgeries against the fail-safe's latch and release), side by side; it
prints the table of cycles and ms (firmware/README.md, "Cycles on the chip") and with
``--json PATH`` writes the same numbers.  Needs ``apt-get install -y gcc-avr avr-libc
simavr``.

``sim-build`` compiles firmware/avr/robot_main.c (the robot's firmware with the link on
UART0) for the ATmega328P with the key of KEY_FILE, and firmware/sim/t3sim.c (simavr with
the unicycle on the firmware's plant port and UART0 on a pty) with the system compiler
against libsimavr (``apt-get install -y simavr libsimavr-dev``); bringup --robot avr and
test/test_firmware_avr.py run them.

``key-header`` reads the laptop's key file as the bridge does (docs/protocol.md section 11:
hex, mode 600) and writes it as a C header for the robot sketch
(firmware/arduino/t3robot/link_key.h, git-ignored), created with mode 600.

Exit 0, or 2 with a one-line message when a tool is missing, a build fails or a key is bad.
"""

import argparse
import json
import os
from pathlib import Path
import re
import shutil
import subprocess
import sys
import tempfile
from typing import Dict, Iterable, List, Optional

ROOT = Path(__file__).resolve().parent.parent
LIBRARY = ROOT / 'firmware' / 't3link'
HOST = ROOT / 'firmware' / 'host'
AVR_CYCLES = ROOT / 'firmware' / 'avr' / 'cycles.c'
#: The Debian packages the chip's tests need (tools/dev.py installs them as root).
AVR_PACKAGES = ('gcc-avr', 'avr-libc', 'binutils-avr', 'simavr', 'libsimavr-dev')
AVR_INSTALL = 'apt-get update && apt-get install -y ' + ' '.join(AVR_PACKAGES)
CPU_HZ = 16000000
#: cycles.c's T3_SCENARIO values: what arrives besides the laptop's commands at 50 Hz
#: (the trickle: forgeries far below the MAC budget, against the fail-safe's latch and release).
SCENARIOS = ('clean', 'forged SYNC flood', 'stale flood', 'malformed flood',
             'forged trickle')
#: A scenario is 11 s of the chip: about 20 s of one core (the laptop's HMACs add to it).
CYCLES_TIMEOUT = 900
PROGRAMS = ('t3link_cli', 't3robot_host', 't3link_fuzz')
#: The simulated robot body (the unicycle and its options), shared by t3robot_host and t3sim.
PLANT = ROOT / 'firmware' / 'plant'
#: Host programs' sources beyond their own and the library's.
PROGRAM_SOURCES = {'t3robot_host': [PLANT / 't3plant.c']}
#: What the sanitizer build needs (the pty robot runs in its plain build only).
SANITIZED = ('t3link_cli', 't3link_fuzz')
STRICT = ['-std=c99', '-Wall', '-Wextra', '-Werror', '-pedantic']
SANITIZE = ['-O1', '-g', '-fno-omit-frame-pointer', '-fsanitize=address,undefined',
            '-fno-sanitize-recover=all']
AVR_FLAGS = ['-mmcu=atmega328p', '-DF_CPU=16000000UL', '-Os', '-ffunction-sections',
             '-fdata-sections', '-Wl,--gc-sections', '-fstack-usage']
#: The receive path's deepest chain: byte -> candidate -> command -> counter check -> MAC.
AVR_CHAIN = ('main', 't3_robot_poll', 't3_link_feed', 'candidate', 'command', 'mac_ok',
             'command_mac', 't3_hmac_end', 't3_sha256_final', 't3_sha256_compress_avr')
#: Frames of the assembly functions (no -fstack-usage for them): the registers they push.
AVR_ASM_FRAMES = {'t3_sha256_compress_avr': 20}


class FirmwareError(RuntimeError):
    """A tool is missing or a build failed (the message says which and how to fix it)."""


def library_sources(avr: bool = True) -> List[Path]:
    """
    Return the library's sources.

    :param avr: for the ATmega328P: with its assembly (t3_sha256_avr.S); else the C only.
    """
    return sorted(LIBRARY.glob('*.c')) + (sorted(LIBRARY.glob('*.S')) if avr else [])


def find_compiler(env: Optional[Dict[str, str]] = None) -> str:
    """
    Return the host C compiler: $CC, else cc, gcc or clang on PATH.

    :param env: environment to look in (default os.environ).
    :raises FirmwareError: when there is none.
    """
    env = os.environ if env is None else env
    path = env.get('PATH', '')
    for name in ([env['CC']] if env.get('CC') else []) + ['cc', 'gcc', 'clang']:
        found = shutil.which(name, path=path)
        if found:
            return found
    raise FirmwareError(
        'no C compiler found ($CC = {!r}, none of cc, gcc, clang on PATH): the firmware '
        'tests compile firmware/t3link with the system compiler; install one '
        '(apt-get install -y gcc) or set CC'.format(env.get('CC', '')))


def _run(cmd: List[str], what: str) -> str:
    result = subprocess.run(cmd, capture_output=True, text=True)
    if result.returncode != 0:
        raise FirmwareError('{} failed (exit {}): {}\n{}'.format(
            what, result.returncode, ' '.join(cmd), (result.stdout + result.stderr)[-4000:]))
    return result.stdout


def _parallel(jobs: List[tuple]) -> None:
    """Run (what, cmd) jobs side by side; raise FirmwareError naming every one that failed."""
    running = [(what, cmd, subprocess.Popen(cmd, stdout=subprocess.PIPE,
                                            stderr=subprocess.STDOUT, text=True))
               for what, cmd in jobs]
    errors = []
    for what, cmd, proc in running:
        output, _ = proc.communicate()
        if proc.returncode != 0:
            errors.append('{} failed (exit {}): {}\n{}'.format(
                what, proc.returncode, ' '.join(cmd), output[-4000:]))
    if errors:
        raise FirmwareError('\n'.join(errors))


def build(out_dir: Path, programs: Iterable[str] = PROGRAMS, sanitize: bool = False,
          cc: Optional[str] = None) -> Dict[str, Path]:
    """
    Compile the host programs with the library, strictly; return name -> executable.

    The library is compiled once, then each program against its objects.

    :param out_dir: directory for the executables (created).
    :param programs: names of firmware/host/<name>.c.
    :param sanitize: build with AddressSanitizer and UBSan (any finding aborts).
    :param cc: compiler (default :func:`find_compiler`).
    :raises FirmwareError: no compiler, or a warning or error in the build.
    """
    cc = cc or find_compiler()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    suffix = '_asan' if sanitize else ''
    flags = STRICT + (SANITIZE if sanitize else ['-O2']) + ['-I', str(LIBRARY)]
    sources = library_sources(avr=False)
    objects = [out_dir / '{}{}.o'.format(source.stem, suffix) for source in sources]
    _parallel([('compiling ' + source.name, [cc] + flags + ['-c', str(source), '-o', str(obj)])
               for source, obj in zip(sources, objects)])
    built = {name: out_dir / (name + suffix) for name in programs}
    _parallel([('compiling ' + name, [cc] + flags + ['-I', str(PLANT), str(HOST / (name + '.c'))] +
                [str(source) for source in PROGRAM_SOURCES.get(name, [])] +
                [str(obj) for obj in objects] + ['-lm', '-o', str(target)])
               for name, target in built.items()])
    return built


def _stack_usage(directory: Path) -> Dict[str, int]:
    """Read the -fstack-usage files: function -> bytes of its own frame."""
    usage = {}
    for su in directory.glob('*.su'):
        for line in su.read_text().splitlines():
            # file.c:LINE:COL:function<TAB>bytes<TAB>static|dynamic
            match = re.match(r'.*:(\w+)\t(\d+)\t', line)
            if match:
                usage[match.group(1)] = max(usage.get(match.group(1), 0), int(match.group(2)))
    return usage


def need_tools(*tools: str) -> None:
    """
    Check that the AVR tool chain's programs are on PATH.

    :raises FirmwareError: naming the first one missing and the apt-get line that installs it.
    """
    for tool in tools:
        if shutil.which(tool) is None:
            raise FirmwareError('{} not found: {}'.format(tool, AVR_INSTALL))


def avr_compile(sources: Iterable[Path], elf: Path, defines: Iterable[str] = ()) -> None:
    """
    Compile and link C sources with the library for the ATmega328P (-Os, strict).

    :param sources: the program's own C files (the library's are added).
    :param elf: the ELF to write.
    :param defines: -D options.
    :raises FirmwareError: a warning or error in the build.
    """
    _run(['avr-gcc'] + AVR_FLAGS[:-1] + STRICT + list(defines) + ['-I', str(LIBRARY)] +
         [str(source) for source in list(sources) + library_sources()] + ['-lm', '-o', str(elf)],
         'avr-gcc ' + elf.name)


def _simavr_values(output: str) -> Dict[str, int]:
    """Read cycles.c's `T3 name value` lines out of simavr's output (colour escapes)."""
    return {name: int(value) for name, value in re.findall(r'T3 (\w+) (\d+)', output)}


def avr_cycles(scenarios: Iterable[int] = range(len(SCENARIOS))) -> Dict[str, Dict]:
    """
    Run firmware/avr/cycles.c in simavr at 16 MHz, one process per scenario.

    :param scenarios: indices into SCENARIOS.
    :returns: scenario name -> cycles.c's values, and the derived: ``cpu_share`` (the
        loop's cycles over the run's), ``failsafe_to_zero_ticks`` (ticks from the latch to
        the first tick with the motors at zero; None without a latch) and ``ms`` of each
        ``*_max`` value.
    :raises FirmwareError: a tool missing, a build failing, or a run that did not finish.
    """
    need_tools('avr-gcc', 'simavr')
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        elves = {}
        for n in scenarios:
            elves[n] = work / 'cycles{}.elf'.format(n)
        _parallel([('avr-gcc cycles.c scenario {}'.format(n),
                    ['avr-gcc'] + AVR_FLAGS[:-1] + STRICT + ['-DT3_SCENARIO={}'.format(n),
                                                             '-I', str(LIBRARY)] +
                    [str(AVR_CYCLES)] + [str(s) for s in library_sources()] +
                    ['-lm', '-o', str(elf)]) for n, elf in elves.items()])
        running = {n: subprocess.Popen(['simavr', '-m', 'atmega328p', '-f', str(CPU_HZ),
                                        str(elf)], stdout=subprocess.PIPE,
                                       stderr=subprocess.STDOUT, text=True)
                   for n, elf in elves.items()}
        try:
            for n, proc in running.items():
                try:
                    output, _ = proc.communicate(timeout=CYCLES_TIMEOUT)
                except subprocess.TimeoutExpired:
                    raise FirmwareError('simavr {} (scenario {}) did not end within {} s'.format(
                        elves[n].name, SCENARIOS[n], CYCLES_TIMEOUT)) from None
                values = _simavr_values(output)
                if proc.returncode != 0 or 'T3 end' not in output:
                    raise FirmwareError('simavr {} (scenario {}) did not finish (exit {}): {}'
                                        .format(elves[n].name, SCENARIOS[n], proc.returncode,
                                                output[-2000:]))
                values['cpu_share'] = values['link_cycles'] / values['elapsed']
                values['failsafe_to_zero_ticks'] = (
                    values['zero_tick'] - values['failsafe_tick'] if values['failsafe_seen'] and
                    values['zero_seen'] else None)
                values['ms'] = {name[:-4]: 1000.0 * value / CPU_HZ
                                for name, value in values.items() if name.endswith('_max')}
                results[SCENARIOS[n]] = values
        finally:
            # A program that crashed may never reach its sleep: no simavr outlives the call.
            for proc in running.values():
                if proc.poll() is None:
                    proc.kill()
                    proc.wait()
    return results


#: The table's columns: (heading, cycles.c's name of the largest value).
CYCLE_COLUMNS = (('genuine', 'genuine'), ('forged', 'forged'), ('stale', 'stale'),
                 ('malformed', 'malformed'), ('telemetry', 'telemetry'), ('SEAL', 'seal'),
                 ('drive+limits', 'drive'), ('worst tick', 'tick'), ('latest tick', 'late'))


def cycles_table(results: Dict[str, Dict]) -> str:
    """Format :func:`avr_cycles`' results as the README's table (largest cycles, ms)."""
    first = next(iter(results.values()))
    lines = ['ATmega328P at 16 MHz in simavr (exact cycle counts; _delay_ms(10) = {} cycles)'
             .format(first['delay_10ms']),
             'one HMAC-SHA256 of a command: {} cycles ({:.2f} ms); t3_link_drive: {} cycles'
             .format(first['hmac_command'], 1000.0 * first['hmac_command'] / CPU_HZ,
                     first['drive_call']),
             'largest per unit / tick, cycles (ms); "-" none arrived:',
             '| scenario | ' + ' | '.join(h for h, _ in CYCLE_COLUMNS) +
             ' | ticks late > 2 ms | CPU | fail-safe -> motors 0 |',
             '|' + '---|' * (len(CYCLE_COLUMNS) + 4)]
    for name, values in results.items():
        cells = []
        for _, key in CYCLE_COLUMNS:
            if values[key + '_n'] == 0:
                cells.append('-')
            else:
                cells.append('{:,} ({:.2f})'.format(values[key + '_max'], values['ms'][key]))
        zero = values['failsafe_to_zero_ticks']
        lines.append('| {} | {} | {} of {} | {:.1f} % | {} |'.format(
            name, ' | '.join(cells), values['late_over_2ms'], values['ticks'],
            100.0 * values['cpu_share'],
            'no latch' if zero is None else '{} tick{}'.format(zero, '' if zero == 1 else 's')))
    return '\n'.join(lines)


SIM = ROOT / 'firmware' / 'sim' / 't3sim.c'
AVR_ROBOT = ROOT / 'firmware' / 'avr' / 'robot_main.c'
SIMAVR_INCLUDE = Path('/usr/include/simavr')


def sim_build(key_file: str, out_dir: Path, limits: Iterable[str] = (),
              cc: Optional[str] = None) -> Dict[str, Path]:
    """
    Build the simulated robot: the firmware ELF for the chip and the t3sim harness.

    :param key_file: the link's key file (read as the bridge reads it; mode 600).
    :param out_dir: directory for robot.elf and t3sim (created; the key header is removed
        after the build).
    :param limits: -D options of robot_main.c (T3_SIM_V_MAX, ..., T3_ROBOT_ID).
    :returns: {'elf': ..., 't3sim': ...}.
    :raises FirmwareError: a tool or header missing, the key refused, or a build failed.
    """
    need_tools('avr-gcc')
    if not (SIMAVR_INCLUDE / 'sim_avr.h').exists():
        raise FirmwareError('{} not found: {}'.format(SIMAVR_INCLUDE / 'sim_avr.h', AVR_INSTALL))
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    header_dir = Path(tempfile.mkdtemp(dir=str(out_dir)))
    try:
        key_header(key_file, header_dir / 'link_key.h')
        elf = out_dir / 'robot.elf'
        avr_compile([AVR_ROBOT], elf, ['-I', str(header_dir)] + list(limits))
    finally:
        shutil.rmtree(str(header_dir))
    harness = out_dir / 't3sim'
    _run([cc or find_compiler()] + STRICT[:-1] + ['-O2', '-I', str(SIMAVR_INCLUDE),
                                                  '-I', str(SIMAVR_INCLUDE / 'parts'),
                                                  '-I', str(PLANT), str(SIM),
                                                  str(PLANT / 't3plant.c'),
                                                  '-lsimavr', '-lsimavrparts',
                                                  '-lpthread', '-lutil', '-lm', '-o',
                                                  str(harness)], 'compiling t3sim.c')
    return {'elf': elf, 't3sim': harness}


def _throwaway_key_header(directory: Path) -> None:
    """Write link_key.h with a throw-away key into directory (sizes do not depend on it)."""
    key_file = directory / 'throwaway.key'
    descriptor = os.open(str(key_file), os.O_WRONLY | os.O_CREAT, 0o600)
    with os.fdopen(descriptor, 'w') as handle:
        handle.write(bytes(range(32)).hex() + '\n')
    key_header(str(key_file), directory / 'link_key.h')


def plant_args(plant) -> List[str]:
    """
    Return t3sim's and t3robot_host's plant options for a unicycle's settings.

    Both programs take the same options; ``plant`` is a core.plants.PlantSettings.

    :raises FirmwareError: not a unicycle, or one with noise (t3sim models none).
    """
    if plant.model != 'unicycle' or plant.d.noise_std != 0.0:
        raise FirmwareError('the simulated chip drives a noise-free unicycle: plant.model = '
                            '{!r}, d.noise_std = {!r}'.format(plant.model, plant.d.noise_std))
    args = ['--x0'] + [repr(float(v)) for v in plant.x0]
    for term in plant.F.terms:
        args += ['--F', term.kind, repr(term.coef), str(term.i), str(term.j)]
    args += ['--d-constant', repr(plant.d.constant)]
    for amplitude, frequency, phase in plant.d.sinusoids:
        args += ['--d-sin', repr(amplitude), repr(frequency), repr(phase)]
    return args + ['--T', repr(plant.T), '--substeps', str(plant.substeps)]


def sim_robot_command(plant, key_file: str, out_dir: Path, link: Path, stats: Path,
                      drive: Optional[tuple] = None, robot_id: int = 0) -> List[str]:
    """
    Build the simulated robot and return the t3sim command line that runs it.

    :param plant: the unicycle (core.plants.PlantSettings).
    :param key_file: the link's key file.
    :param out_dir: where the ELF and t3sim go.
    :param link: the symbolic link to the chip's pty (the bridge's port).
    :param stats: t3sim's statistics file (JSON, written at exit).
    :param drive: (a_max, alpha_max) of the drive, or None for no limits.
    :param robot_id: the robot's id (v3: bound into every MAC; its key is the robot's own).
    :raises FirmwareError: as :func:`sim_build` and :func:`plant_args`.
    """
    plant_options = plant_args(plant)
    if not 0 <= int(robot_id) <= 65535:
        raise FirmwareError('robot_id = {!r}: allowed 0..65535'.format(robot_id))
    defines = ['-DT3_ROBOT_ID={}'.format(int(robot_id))]
    if drive is not None:
        defines += ['-DT3_SIM_A_MAX={!r}'.format(float(drive[0])),
                    '-DT3_SIM_ALPHA_MAX={!r}'.format(float(drive[1]))]
    built = sim_build(key_file, out_dir, defines)
    return [str(built['t3sim']), '--elf', str(built['elf']), '--link', str(link),
            '--stats', str(stats)] + plant_options


def avr_size() -> Dict[str, int]:
    """
    Measure the library with the bare-metal robot firmware (robot_main.c) on ATmega328P.

    :returns: text, data, bss, flash (text + data), ram_static (data + bss), stack (the
        frames of AVR_CHAIN summed, plus 2 bytes of return address per call) and ram
        (ram_static + stack).
    :raises FirmwareError: avr-gcc or avr-size missing, or the build failed.
    """
    need_tools('avr-gcc', 'avr-size')
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        _throwaway_key_header(work)
        elf = work / 'robot.elf'
        objects = []
        for source in library_sources() + [AVR_ROBOT]:
            obj = work / (source.stem + '.o')
            _run(['avr-gcc'] + AVR_FLAGS + STRICT +
                 ['-I', str(LIBRARY), '-I', str(work), '-c', str(source), '-o', str(obj)],
                 'avr-gcc ' + source.name)
            objects.append(str(obj))
        _run(['avr-gcc'] + AVR_FLAGS + objects + ['-lm', '-o', str(elf)], 'avr-gcc link')
        # Berkeley format: text data bss dec hex filename
        fields = _run(['avr-size', '-B', str(elf)], 'avr-size').splitlines()[1].split()
        text, data, bss = (int(v) for v in fields[:3])
        frames = dict(_stack_usage(work), **AVR_ASM_FRAMES)
    missing = [name for name in AVR_CHAIN if name not in frames]
    # A function inlined into its caller has no frame of its own: its stack is the caller's.
    stack = sum(frames.get(name, 0) + 2 for name in AVR_CHAIN)
    return {'text': text, 'data': data, 'bss': bss, 'flash': text + data,
            'ram_static': data + bss, 'stack': stack, 'ram': data + bss + stack,
            'inlined': len(missing)}


def key_header(key_file: str, out: Path) -> None:
    """
    Write the link key of ``key_file`` as the C header the robot sketch includes.

    :raises FirmwareError: the key file is refused (the message says why, never the key).
    """
    sys.path.insert(0, str(ROOT))
    from t3mpc_ros import link as protocol
    try:
        key = protocol.load_key(key_file, None)
    except protocol.ProtocolError as err:
        raise FirmwareError(str(err)) from None
    rows = [', '.join('0x{:02x}'.format(b) for b in key[i:i + 12])
            for i in range(0, len(key), 12)]
    text = ('/* The radio link key, from {} by tools/firmware.py key-header.  Secret:\n'
            ' * never commit it (git-ignored); lock the flash after programming\n'
            ' * (firmware/README.md). */\n'
            '#ifndef T3_LINK_KEY_H\n#define T3_LINK_KEY_H\n#include <stdint.h>\n'
            '/* In flash on AVR (copied out for init, then wiped): not a RAM copy. */\n'
            '#ifdef __AVR__\n#include <avr/pgmspace.h>\n#define T3_KEY_STORAGE PROGMEM\n'
            '#else\n#define T3_KEY_STORAGE\n#endif\n'
            'static const uint8_t T3_LINK_KEY[{}] T3_KEY_STORAGE = {{\n    {}}};\n'
            '#endif\n').format(
                os.path.basename(key_file), len(key), ',\n    '.join(rows))
    out = Path(out)
    descriptor = os.open(str(out), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, 'w') as handle:
        handle.write(text)
    os.chmod(str(out), 0o600)


ARDUINO_AVR = Path('/usr/share/arduino/hardware/arduino/avr')
SKETCHES = ROOT / 'firmware' / 'arduino'
BUILDER_PLATFORM = Path('/usr/share/arduino-builder')


def sketch_sizes(rf24: Path, arduino: Path = ARDUINO_AVR) -> Dict[str, Dict[str, int]]:
    """
    Build firmware/arduino/t3robot and t3bridge for an Uno with arduino-builder.

    The build is the Arduino IDE's (its platform.txt, -flto, only what is used linked in),
    with firmware/t3link and the RF24 checkout as libraries and a throw-away key.

    :param rf24: an RF24 library directory (RF24.cpp, RF24.h).
    :param arduino: the Arduino AVR core (its hardware folder is two levels up).
    :returns: sketch -> {'flash', 'ram_static'} in bytes, as arduino-builder reports them.
    :raises FirmwareError: a directory or tool is missing, or a build failed.
    """
    rf24, arduino = Path(rf24), Path(arduino)
    for path, what in ((rf24 / 'RF24.cpp', 'an RF24 checkout (--rf24)'),
                       (arduino / 'cores' / 'arduino' / 'Arduino.h',
                        'the Arduino AVR core (apt-get install -y arduino-core-avr)')):
        if not path.exists():
            raise FirmwareError('{} not found: need {}'.format(path, what))
    if shutil.which('arduino-builder') is None:
        raise FirmwareError('arduino-builder not found: apt-get install -y arduino-builder')
    sizes = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        shutil.copytree(str(LIBRARY), str(work / 'libraries' / 't3link'))
        shutil.copytree(str(rf24), str(work / 'libraries' / 'RF24'),
                        ignore=shutil.ignore_patterns('examples*', 'docs', 'pyRF24', '.git'))
        for sketch in ('t3robot', 't3bridge'):
            folder = work / sketch
            shutil.copytree(str(SKETCHES / sketch), str(folder))
            _throwaway_key_header(folder)
            (folder / 'throwaway.key').unlink()
            build = work / ('build_' + sketch)
            build.mkdir()
            output = _run(['arduino-builder', '-compile',
                           '-hardware', str(arduino.parent.parent),
                           '-hardware', str(BUILDER_PLATFORM), '-tools', '/usr/bin',
                           '-libraries', str(work / 'libraries'), '-fqbn', 'arduino:avr:uno',
                           '-build-path', str(build),
                           # Debian's core (1.8.19) takes DECIMAL_DIG from a newer avr-libc
                           # than the 2.0 beside Debian's avr-gcc 5.4; 17 is its value.
                           '-prefs=compiler.cpp.extra_flags=-DDECIMAL_DIG=17',
                           '-prefs=runtime.tools.avr-gcc.path=/usr',
                           str(folder / (sketch + '.ino'))], 'arduino-builder ' + sketch)
            flash = re.search(r'Sketch uses (\d+) bytes', output)
            ram = re.search(r'Global variables use (\d+) bytes', output)
            if not flash or not ram:
                raise FirmwareError('arduino-builder {}: no size in its output:\n{}'.format(
                    sketch, output[-2000:]))
            sizes[sketch] = {'flash': int(flash.group(1)), 'ram_static': int(ram.group(1))}
    return sizes


def main(argv: Optional[List[str]] = None) -> int:
    """Run the command line (see the module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0].strip())
    sub = parser.add_subparsers(dest='command', required=True)
    build_cmd = sub.add_parser('build', help='compile the host programs')
    build_cmd.add_argument('out_dir')
    build_cmd.add_argument('--sanitize', action='store_true', help='ASan + UBSan build')
    size_cmd = sub.add_parser('avr-size', help='flash and RAM on an ATmega328P')
    size_cmd.add_argument('--rf24', help='RF24 library directory: also size the sketches')
    size_cmd.add_argument('--arduino', default=str(ARDUINO_AVR), help='Arduino AVR core')
    cycles_cmd = sub.add_parser('cycles', help='CPU cycles on a 16 MHz ATmega328P (simavr)')
    cycles_cmd.add_argument('--json', help='also write the numbers to this JSON file')
    sim_cmd = sub.add_parser('sim-build', help='the simulated robot (firmware ELF, t3sim)')
    sim_cmd.add_argument('key_file')
    sim_cmd.add_argument('out_dir')
    header_cmd = sub.add_parser('key-header', help="the robot sketch's key header")
    header_cmd.add_argument('key_file')
    header_cmd.add_argument('out')
    args = parser.parse_args(argv)
    try:
        if args.command == 'build':
            for name, path in build(Path(args.out_dir), sanitize=args.sanitize).items():
                print('{}: {}'.format(name, path))
        elif args.command == 'cycles':
            results = avr_cycles()
            print(cycles_table(results))
            if args.json:
                Path(args.json).write_text(json.dumps(
                    {'cpu_hz': CPU_HZ, 'scenarios': results}, indent=2) + '\n')
                print('wrote', args.json)
        elif args.command == 'sim-build':
            for name, path in sim_build(args.key_file, Path(args.out_dir)).items():
                print('{}: {}'.format(name, path))
        elif args.command == 'key-header':
            key_header(args.key_file, Path(args.out))
            print('wrote {} (mode 600)'.format(args.out))
        else:
            size = avr_size()
            print('ATmega328P (32768 bytes flash, 2048 bytes RAM), avr-gcc -Os:')
            print('  flash {flash} bytes (text {text} + data {data})'.format(**size))
            print('  RAM   {ram} bytes: static {ram_static} (data {data} + bss {bss}) + '
                  'stack {stack} (deepest receive chain, {inlined} of its functions '
                  'inlined)'.format(**size))
            if args.rf24:
                for sketch, numbers in sketch_sizes(Path(args.rf24), Path(args.arduino)).items():
                    print('  sketch {}: flash {} bytes, static RAM {} bytes (Uno, '
                          'arduino-builder)'.format(sketch, numbers['flash'],
                                                    numbers['ram_static']))
    except FirmwareError as err:
        print('firmware: {}'.format(err), file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
