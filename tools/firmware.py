#!/usr/bin/env python3
"""
Build the robot-side C library (firmware/t3link) for the host, or measure it for the AVR.

Usage::

    python3 tools/firmware.py build OUT_DIR [--sanitize]   # host programs, system cc
    python3 tools/firmware.py avr-size [--rf24 DIR]        # flash and RAM on ATmega328P
    python3 tools/firmware.py key-header KEY_FILE OUT.h     # the robot sketch's key

``build`` compiles firmware/t3link with the host programs of firmware/host (t3link_cli,
t3robot_host, t3link_fuzz) at ``-std=c99 -Wall -Wextra -Werror -pedantic``, with
AddressSanitizer and UBSan when asked; the tests (test/test_firmware.py) call
:func:`build`.  The compiler is ``$CC``, else the first of cc, gcc, clang on PATH.

``avr-size`` compiles the library and firmware/avr/size_probe.c (a bare-metal robot main
loop: UART bytes in, the link, odometry in float, frames out) with avr-gcc for the
ATmega328P (-Os, unused sections dropped) and prints flash (text + data), static RAM
(data + bss) and the stack of the deepest call chain (from -fstack-usage).  Install the
tool chain first: ``apt-get install -y gcc-avr avr-libc binutils-avr``.  With ``--rf24 DIR``
(an RF24 library checkout, e.g. ~/Arduino/libraries/RF24) it also builds the two sketches
of firmware/arduino for the Uno as the Arduino IDE does (its platform.txt flags, -flto) with
the Arduino AVR core (``apt-get install -y arduino-core-avr``, or ``--arduino DIR``) and a
throw-away key, and prints their flash and static RAM.

``key-header`` reads the laptop's key file as the bridge does (docs/protocol.md section 11:
hex, mode 600) and writes it as a C header for the robot sketch
(firmware/arduino/t3robot/link_key.h, git-ignored), created with mode 600.

Exit 0, or 2 with a one-line message when a tool is missing, a build fails or a key is bad.
"""

import argparse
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
AVR_PROBE = ROOT / 'firmware' / 'avr' / 'size_probe.c'
PROGRAMS = ('t3link_cli', 't3robot_host', 't3link_fuzz')
#: What the sanitizer build needs (the pty robot runs in its plain build only).
SANITIZED = ('t3link_cli', 't3link_fuzz')
STRICT = ['-std=c99', '-Wall', '-Wextra', '-Werror', '-pedantic']
SANITIZE = ['-O1', '-g', '-fno-omit-frame-pointer', '-fsanitize=address,undefined',
            '-fno-sanitize-recover=all']
AVR_FLAGS = ['-mmcu=atmega328p', '-DF_CPU=16000000UL', '-Os', '-ffunction-sections',
             '-fdata-sections', '-Wl,--gc-sections', '-fstack-usage']
#: The receive path's deepest chain: byte -> candidate -> command -> counter check -> MAC.
AVR_CHAIN = ('main', 't3_link_feed', 'candidate', 'command', 'mac_ok', 'command_mac',
             't3_hmac_end', 't3_sha256_final', 'compress')


class FirmwareError(RuntimeError):
    """A tool is missing or a build failed (the message says which and how to fix it)."""


def library_sources() -> List[Path]:
    """Return the library's C files."""
    return sorted(LIBRARY.glob('*.c'))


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
    objects = [out_dir / '{}{}.o'.format(source.stem, suffix) for source in library_sources()]
    _parallel([('compiling ' + source.name, [cc] + flags + ['-c', str(source), '-o', str(obj)])
               for source, obj in zip(library_sources(), objects)])
    built = {name: out_dir / (name + suffix) for name in programs}
    _parallel([('compiling ' + name, [cc] + flags + [str(HOST / (name + '.c'))] +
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


def avr_size() -> Dict[str, int]:
    """
    Measure the library with a bare-metal robot loop for the ATmega328P.

    :returns: text, data, bss, flash (text + data), ram_static (data + bss), stack (the
        frames of AVR_CHAIN summed, plus 2 bytes of return address per call) and ram
        (ram_static + stack).
    :raises FirmwareError: avr-gcc or avr-size missing, or the build failed.
    """
    for tool in ('avr-gcc', 'avr-size'):
        if shutil.which(tool) is None:
            raise FirmwareError('{} not found: apt-get update && apt-get install -y gcc-avr '
                                'avr-libc binutils-avr'.format(tool))
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        elf = work / 'probe.elf'
        objects = []
        for source in library_sources() + [AVR_PROBE]:
            obj = work / (source.stem + '.o')
            _run(['avr-gcc'] + AVR_FLAGS + STRICT +
                 ['-I', str(LIBRARY), '-c', str(source), '-o', str(obj)],
                 'avr-gcc ' + source.name)
            objects.append(str(obj))
        _run(['avr-gcc'] + AVR_FLAGS + objects + ['-lm', '-o', str(elf)], 'avr-gcc link')
        # Berkeley format: text data bss dec hex filename
        fields = _run(['avr-size', '-B', str(elf)], 'avr-size').splitlines()[1].split()
        text, data, bss = (int(v) for v in fields[:3])
        frames = _stack_usage(work)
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
            'static const uint8_t T3_LINK_KEY[{}] = {{\n    {}}};\n#endif\n').format(
                os.path.basename(key_file), len(key), ',\n    '.join(rows))
    out = Path(out)
    descriptor = os.open(str(out), os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(descriptor, 'w') as handle:
        handle.write(text)
    os.chmod(str(out), 0o600)


ARDUINO_AVR = Path('/usr/share/arduino/hardware/arduino/avr')
SKETCHES = ROOT / 'firmware' / 'arduino'
#: The Arduino IDE's flags for an Uno (platform.txt of the AVR core 1.8).
_UNO = ['-mmcu=atmega328p', '-DF_CPU=16000000L', '-DARDUINO=10819', '-DARDUINO_AVR_UNO',
        '-DARDUINO_ARCH_AVR', '-Os', '-g', '-ffunction-sections', '-fdata-sections', '-flto']
_UNO_C = ['-std=gnu11', '-fno-fat-lto-objects']
# DECIMAL_DIG: Debian's core (1.8.19) takes it from a newer avr-libc's float.h than the
# avr-libc 2.0 beside Debian's avr-gcc 5.4; 17 is its value for a 64-bit double.
_UNO_CPP = ['-std=gnu++11', '-fpermissive', '-fno-exceptions', '-fno-threadsafe-statics',
            '-Wno-error=narrowing', '-DDECIMAL_DIG=17']


def sketch_sizes(rf24: Path, arduino: Path = ARDUINO_AVR) -> Dict[str, Dict[str, int]]:
    """
    Build firmware/arduino/t3robot and t3bridge for an Uno; return their sizes.

    :param rf24: an RF24 library directory (RF24.cpp, RF24.h).
    :param arduino: the Arduino AVR core (cores/, variants/, libraries/).
    :returns: sketch -> {'flash', 'ram_static'} in bytes.
    :raises FirmwareError: a directory or tool is missing, or a build failed.
    """
    rf24, arduino = Path(rf24), Path(arduino)
    for path, what in ((rf24 / 'RF24.cpp', 'an RF24 checkout (--rf24)'),
                       (arduino / 'cores' / 'arduino' / 'Arduino.h',
                        'the Arduino AVR core (apt-get install -y arduino-core-avr)')):
        if not path.exists():
            raise FirmwareError('{} not found: need {}'.format(path, what))
    core = arduino / 'cores' / 'arduino'
    includes = ['-I', str(core), '-I', str(arduino / 'variants' / 'standard'),
                '-I', str(arduino / 'libraries' / 'SPI' / 'src'),
                '-I', str(arduino / 'libraries' / 'EEPROM' / 'src'), '-I', str(rf24),
                '-I', str(LIBRARY)]
    sizes = {}
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        # A throw-away key: the size does not depend on its value.
        (work / 'link_key.h').write_text(
            'static const unsigned char T3_LINK_KEY[32] = {' +
            ', '.join(str(i) for i in range(32)) + '};\n')
        common = sorted(core.glob('*.c')) + sorted(core.glob('*.cpp')) + sorted(
            core.glob('*.S')) + [arduino / 'libraries' / 'SPI' / 'src' / 'SPI.cpp',
                                 rf24 / 'RF24.cpp'] + library_sources()
        objects = []
        for n, source in enumerate(common):
            obj = work / '{}_{}.o'.format(n, source.stem)
            cpp = source.suffix == '.cpp'
            _run(['avr-g++' if cpp else 'avr-gcc'] + _UNO + (_UNO_CPP if cpp else _UNO_C) +
                 (['-x', 'assembler-with-cpp'] if source.suffix == '.S' else []) +
                 includes + ['-c', str(source), '-o', str(obj)], 'compiling ' + source.name)
            objects.append(str(obj))
        for sketch in ('t3robot', 't3bridge'):
            source = work / (sketch + '.cpp')
            ino = SKETCHES / sketch / (sketch + '.ino')
            source.write_text('#include <Arduino.h>\n#line 1 "{}"\n{}'.format(
                ino.name, ino.read_text()))
            obj = work / (sketch + '.o')
            _run(['avr-g++'] + _UNO + _UNO_CPP + ['-I', str(work)] + includes +
                 ['-c', str(source), '-o', str(obj)], 'compiling ' + ino.name)
            elf = work / (sketch + '.elf')
            _run(['avr-gcc', '-mmcu=atmega328p', '-Os', '-flto', '-fuse-linker-plugin',
                  '-Wl,--gc-sections', str(obj)] + objects + ['-lm', '-o', str(elf)],
                 'linking ' + sketch)
            fields = _run(['avr-size', '-B', str(elf)], 'avr-size').splitlines()[1].split()
            text, data, bss = (int(v) for v in fields[:3])
            sizes[sketch] = {'flash': text + data, 'ram_static': data + bss}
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
    header_cmd = sub.add_parser('key-header', help="the robot sketch's key header")
    header_cmd.add_argument('key_file')
    header_cmd.add_argument('out')
    args = parser.parse_args(argv)
    try:
        if args.command == 'build':
            for name, path in build(Path(args.out_dir), sanitize=args.sanitize).items():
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
                    print('  sketch {}: flash {} bytes, static RAM {} bytes (Uno, Arduino '
                          'core flags, -flto)'.format(sketch, numbers['flash'],
                                                      numbers['ram_static']))
    except FirmwareError as err:
        print('firmware: {}'.format(err), file=sys.stderr)
        return 2
    return 0


if __name__ == '__main__':
    sys.exit(main())
