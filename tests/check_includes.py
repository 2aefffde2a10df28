#!/usr/bin/env python3
"""The include rules between semmap's folders (docs/architecture.md, "Include rules").

    python3 tests/check_includes.py SOURCE_DIR

Reads every `#include "..."` (and `#include <semmap/...>`) of the project's .h and .cpp files,
finds the file it names the way the compiler does (beside the including file, then in the
include directories the CMakeLists.txt files give, then the headers protoc generates), and checks
the part of the tree that file belongs to against RULES below. Exits 1 with one line per problem:
an include the rules forbid that is not in EXCEPTIONS, an include it cannot place, and an entry of
EXCEPTIONS that no longer occurs (so the list only shrinks and says what is true). Exits 0 with a
one-line summary otherwise. `CTest` runs it as IncludeRules; tests/check_includes_test.py is its
own test. Standard library only.

The rules follow the CMake link graph: a part may include its own headers and the public headers
of the targets it links (PUBLIC links carry over, as they do in CMake). A target's public headers
may include only the public headers of what it links PUBLIC. Private headers (a library's src/)
are for that library, its tests and its benchmarks.
"""

import os
import re
import subprocess
import sys

# Where an included file lives: the first entry whose path is the file or a folder holding it
# (entries are tried longest first). Public headers are named after their CMake target, private
# ones after their folder.
PARTS = {
    "proto/": "semmap_proto",
    "proto/convert/include/": "semmap_convert",
    "proto/convert/src/": "proto/convert/src",
    "mapstore/include/semmap/mapstore/params_cli.h": "semmap_params_cli",
    "mapstore/include/": "semmap_mapstore",
    "mapstore/src/": "mapstore/src",
    "classifier/include/": "semmap_classifier_types",
    "classifier/features/include/": "semmap_features",
    "classifier/features/src/": "classifier/features/src",
    "classifier/inference/include/": "semmap_inference",
    "classifier/inference/src/": "classifier/inference/src",
    "classifier/eval/include/": "semmap_metrics",
    "classifier/eval/src/": "classifier/eval/src",
    "classifier/pipeline/include/": "semmap_classifier",
    "classifier/pipeline/src/": "classifier/pipeline/src",
    "classifier/proto/": "classifier/pipeline/src",  # the model file's private protobuf
    "planning/traversable/include/": "semmap_traversable",
    "planning/traversable/src/": "planning/traversable/src",
    "planning/planner/include/": "semmap_planner",
    "planning/planner/src/": "planning/planner/src",
    "server/include/": "semmap_server",
    "server/include/semmap/server/server_flags.h": "semmap_server_flags",
    "server/src/": "server/src",
    # semmap_server_flags' sources (it parses flags, with CLI11, and talks to systemd: notify.*)
    # and semmapd's main, which links it.
    "server/src/server_flags.cpp": "server/src[flags]",
    "server/src/notify.h": "server/src[flags]",
    "server/src/notify.cpp": "server/src[flags]",
    "server/src/semmapd_main.cpp": "semmapd",
    # The ingest pipeline inside server/src (the maps, their journals, the workers, the models):
    # it speaks domain types only, so it includes neither protobuf nor an RPC handler's header.
    "server/src/map_registry.h": "server/src[registry]",
    "server/src/map_registry.cpp": "server/src[registry]",
    "server/src/model_store.h": "server/src[registry]",
    "server/src/model_store.cpp": "server/src[registry]",
    "server/src/labeling.h": "server/src[registry]",
    "server/src/labeling.cpp": "server/src[registry]",
    "server/src/writer_first_mutex.h": "server/src[registry]",
    "server/src/thread_priority.h": "server/src[registry]",
    "server/src/thread_priority.cpp": "server/src[registry]",
    "clients/sim/include/": "semmap_sim",
    "clients/sim/src/": "clients/sim/src",
    "clients/": "clients",
    "tests/": "tests",
    # White-box tests of private headers (their CMake targets add the folder): the server's
    # auth module and map lock, the RPC fuzz harness and the config fuzzer, the store's record
    # codecs (the store tests, the store_record fuzzer and the corpus generator), the lattice and
    # the models' byte reader.
    "tests/mapstore/": "tests/mapstore",
    "tests/server/": "tests/server",
    "tests/fuzz/": "tests/fuzz",
    "tests/classifier/inference/": "tests/classifier/inference",
    # The HOR kernel and the voxel-key sort against the expressions they replace.
    "tests/classifier/features/": "tests/classifier/features",
    # The ground planner's world against its cached block links.
    "tests/planning/planner/ground_world_cache_test.cpp": "tests/planning/planner[world]",
    "bench/": "bench",
}

# The include directories of the CMakeLists.txt files (target_include_directories and
# semmap_add_test / semmap_add_fuzzer), searched after the including file's own folder.
INCLUDE_DIRS = [
    "proto/convert/include",
    "mapstore/include",
    "mapstore/src",
    "classifier/include",
    "classifier/features/include",
    "classifier/features/src",
    "classifier/inference/include",
    "classifier/eval/include",
    "classifier/pipeline/include",
    "clients/sim/include",
    "classifier/inference/src",
    "planning/traversable/include",
    "planning/planner/include",
    "planning/planner/src",
    "server/include",
    "server/src",
    "tests",
    "tests/fuzz",
    "tests/classifier/features",
]

# Headers generated by protoc into the build tree: (folder of the .proto files, --proto_path
# relative names, the part the headers belong to, the suffixes generated).
GENERATED = [
    ("proto", "semmap_proto", (".pb.h", ".grpc.pb.h")),  # proto/CMakeLists.txt
    ("classifier/proto", "classifier/pipeline/src", (".pb.h",)),  # classifier/pipeline/CMakeLists.txt
]


def _closure(*groups):
    out = set()
    for g in groups:
        out |= set(g) if not isinstance(g, str) else {g}
    return frozenset(out)


# What each target's public headers may include: itself and what it links PUBLIC (CMake).
MAPSTORE = _closure("semmap_mapstore")  # PUBLIC Eigen3, octomap
PARAMS_CLI = _closure("semmap_params_cli", MAPSTORE)  # INTERFACE semmap_mapstore CLI11
TYPES = _closure("semmap_classifier_types")  # INTERFACE Eigen3
FEATURES = _closure("semmap_features", TYPES, MAPSTORE)
INFERENCE = _closure("semmap_inference", TYPES, MAPSTORE)
METRICS = _closure("semmap_metrics", TYPES, MAPSTORE)
CLASSIFIER = _closure("semmap_classifier", FEATURES, INFERENCE, METRICS, MAPSTORE)
TRAVERSABLE = _closure("semmap_traversable", MAPSTORE)
PLANNER = _closure("semmap_planner", MAPSTORE, TRAVERSABLE)
SERVER = _closure("semmap_server", MAPSTORE, PLANNER)
SERVER_FLAGS = _closure("semmap_server_flags", SERVER)  # PUBLIC semmap_server CLI11
PROTO = _closure("semmap_proto")
SIM = _closure("semmap_sim", MAPSTORE)
CONVERT = _closure("semmap_convert", PROTO, MAPSTORE, PLANNER, TRAVERSABLE)
EVERY_PUBLIC = _closure(PARAMS_CLI, CLASSIFIER, PLANNER, SERVER, SERVER_FLAGS, PROTO, SIM, CONVERT)
TESTS = _closure("tests", "tests/mapstore", "tests/server", "tests/fuzz",
                 "tests/classifier/inference", "tests/classifier/features")
SERVER_PRIVATE = _closure("server/src", "server/src[registry]")

# Who may include what: for each part of the including file, the parts it may include.
RULES = {
    # Libraries: their public headers, then their sources (which see their own src/ too).
    "semmap_mapstore": MAPSTORE,
    "mapstore/src": _closure(MAPSTORE, "mapstore/src"),
    "semmap_params_cli": PARAMS_CLI,
    "semmap_classifier_types": TYPES,
    "semmap_features": FEATURES,
    "classifier/features/src": _closure(FEATURES, "classifier/features/src"),
    "semmap_inference": INFERENCE,
    "classifier/inference/src": _closure(INFERENCE, "classifier/inference/src"),
    "semmap_metrics": METRICS,
    "classifier/eval/src": _closure(METRICS, "classifier/eval/src"),
    "semmap_classifier": CLASSIFIER,
    "classifier/pipeline/src": _closure(CLASSIFIER, "classifier/pipeline/src"),
    "semmap_sim": SIM,
    "clients/sim/src": _closure(SIM, "clients/sim/src"),
    "semmap_traversable": TRAVERSABLE,
    "planning/traversable/src": _closure(TRAVERSABLE, "planning/traversable/src"),
    "semmap_planner": PLANNER,
    "planning/planner/src": _closure(PLANNER, "planning/planner/src"),
    "semmap_convert": CONVERT,
    "proto/convert/src": _closure(CONVERT, "proto/convert/src"),
    # semmap_server links semmap_classifier, semmap_traversable, semmap_convert and semmap_proto
    # PRIVATE.
    "semmap_server": SERVER,
    "server/src": _closure(SERVER, CLASSIFIER, PROTO, CONVERT, SERVER_PRIVATE),
    "server/src[registry]": _closure(SERVER, CLASSIFIER, "server/src[registry]"),
    "semmap_server_flags": SERVER_FLAGS,
    "server/src[flags]": _closure(SERVER_FLAGS, PARAMS_CLI, "server/src[flags]"),
    "semmapd": SERVER_FLAGS,
    # The semmap CLI links the libraries, semmap_server and semmap_proto; not server/src.
    "clients": _closure(EVERY_PUBLIC, "clients"),
    # Tests and benchmarks may include every public header and their own helpers; a few
    # folders of them the private headers they test or measure.
    "tests": _closure(EVERY_PUBLIC, TESTS),
    "tests/server": _closure(EVERY_PUBLIC, TESTS, SERVER_PRIVATE),
    "tests/mapstore": _closure(EVERY_PUBLIC, TESTS, "mapstore/src"),
    "tests/fuzz": _closure(EVERY_PUBLIC, TESTS, SERVER_PRIVATE, "mapstore/src"),
    "tests/classifier/inference": _closure(EVERY_PUBLIC, TESTS, "classifier/inference/src"),
    "tests/classifier/features": _closure(EVERY_PUBLIC, TESTS, "classifier/features/src"),
    "tests/planning/planner[world]": _closure(EVERY_PUBLIC, TESTS, "planning/planner/src"),
    # The k-d tree and the lattice measured against their peers (bench/CMakeLists.txt).
    "bench": _closure(EVERY_PUBLIC, "bench", "classifier/features/src", "classifier/inference/src"),
}

# Includes the rules forbid that exist today, each with what removes it. An entry that no longer
# occurs fails the check: delete it in the change that removes the include.
EXCEPTIONS = [
    # (including file, the include as written, what removes it)
]

INCLUDE_RE = re.compile(r'^\s*#\s*include\s*(?:"([^"]+)"|<(semmap/[^>]+)>)')
SOURCE_SUFFIXES = (".h", ".cpp")


def part_of(path, parts=PARTS):
    """The part `path` (relative, '/'-separated) belongs to, or None when no entry places it."""
    best, best_len = None, -1
    for key, part in parts.items():
        hit = path == key if not key.endswith("/") else path.startswith(key)
        if hit and len(key) > best_len:
            best, best_len = part, len(key)
    return best


def source_files(root):
    """The project's .h and .cpp files, relative to `root`: git's list when `root` is a git
    checkout (tracked and untracked, not ignored), else a walk that skips build folders."""
    try:
        top = subprocess.run(["git", "-C", root, "rev-parse", "--show-toplevel"],
                             capture_output=True, text=True, check=True).stdout.strip()
        if os.path.realpath(top) == os.path.realpath(root):
            out = subprocess.run(
                ["git", "-C", root, "ls-files", "-z", "--cached", "--others", "--exclude-standard",
                 "--", "*.h", "*.cpp"], capture_output=True, text=True, check=True).stdout
            files = sorted({f for f in out.split("\0") if f})
            return [f for f in files if os.path.isfile(os.path.join(root, f))]
    except (OSError, subprocess.CalledProcessError):
        pass
    files = []
    for d, dirs, names in os.walk(root):
        dirs[:] = sorted(x for x in dirs if not x.startswith(".") and not x.startswith("build")
                         and not os.path.exists(os.path.join(d, x, "CMakeCache.txt")))
        for n in names:
            if n.endswith(SOURCE_SUFFIXES):
                files.append(os.path.relpath(os.path.join(d, n), root).replace(os.sep, "/"))
    return sorted(files)


def generated_headers(root):
    """Header name as included -> part, for the headers protoc generates."""
    out = {}
    for folder, part, suffixes in GENERATED:
        base = os.path.join(root, folder)
        for d, _, names in os.walk(base):
            for n in names:
                if n.endswith(".proto"):
                    stem = os.path.relpath(os.path.join(d, n), base).replace(os.sep, "/")[:-6]
                    for s in suffixes:
                        out[stem + s] = part
    return out


def resolve(root, including, name, include_dirs, generated):
    """(path relative to root, or None for a generated header, part) of `name` as included by
    `including`; a str problem instead when it cannot be placed."""
    here = os.path.normpath(os.path.join(os.path.dirname(including), name)).replace(os.sep, "/")
    if not here.startswith("../") and os.path.isfile(os.path.join(root, here)):
        return here, None
    found = []
    for d in include_dirs:
        p = os.path.normpath(os.path.join(d, name)).replace(os.sep, "/")
        if os.path.isfile(os.path.join(root, p)) and p not in found:
            found.append(p)
    if len(found) > 1:
        return "names more than one file (" + ", ".join(found) + "): include it by a longer path"
    if found:
        return found[0], None
    if name in generated:
        return None, generated[name]
    return ("found in no include directory of INCLUDE_DIRS (" + ", ".join(include_dirs) +
            ") and not a generated protobuf header")


def check(root, parts=PARTS, rules=RULES, exceptions=EXCEPTIONS, include_dirs=INCLUDE_DIRS):
    """(problems, number of includes checked, number of files). Each problem is one line."""
    files = source_files(root)
    generated = generated_headers(root)
    problems = []
    seen = set()
    count = 0
    allowed_exceptions = {(f, inc): why for f, inc, why in exceptions}
    for f in files:
        who = part_of(f, parts)
        if who is None or who not in rules:
            problems.append(f"{f}: belongs to no part of the rule table (add its folder to PARTS "
                            "and RULES in tests/check_includes.py)")
            continue
        with open(os.path.join(root, f), encoding="utf-8", errors="replace") as fh:
            lines = fh.readlines()
        for lineno, line in enumerate(lines, 1):
            m = INCLUDE_RE.match(line)
            if not m:
                continue
            name = m.group(1) or m.group(2)
            count += 1
            where = resolve(root, f, name, include_dirs, generated)
            if isinstance(where, str):
                problems.append(f'{f}:{lineno}: #include "{name}" {where}')
                continue
            path, part = where
            if path is not None:
                part = part_of(path, parts)
                if part is None:
                    problems.append(f'{f}:{lineno}: #include "{name}" ({path}) belongs to no part '
                                    "of the rule table (list it in PARTS)")
                    continue
            if part in rules[who]:
                continue
            if (f, name) in allowed_exceptions:
                seen.add((f, name))
                continue
            target = path if path is not None else "generated"
            problems.append(f'{f}:{lineno}: #include "{name}" ({target}, {part}): {who} may '
                            f"include only {', '.join(sorted(rules[who]))}")
    for f, inc, why in exceptions:
        if (f, inc) not in seen:
            problems.append(f'{f}: the exception for #include "{inc}" ({why}) no longer occurs '
                            "(or is allowed now): remove it from EXCEPTIONS in "
                            "tests/check_includes.py")
    return problems, count, len(files)


def main(argv):
    if len(argv) != 2:
        print("usage: check_includes.py SOURCE_DIR", file=sys.stderr)
        return 2
    root = argv[1]
    problems, count, nfiles = check(root)
    for p in problems:
        print(p)
    if problems:
        print(f"check_includes: {len(problems)} problem(s) in {count} includes of {nfiles} files "
              "(docs/architecture.md, \"Include rules\")", file=sys.stderr)
        return 1
    print(f"check_includes: {count} includes of {nfiles} files follow the include rules "
          f"({len(EXCEPTIONS)} known exceptions)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
