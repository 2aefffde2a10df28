#!/usr/bin/env python3
"""tests/check_includes.py on small fake trees laid out like semmap's (no git: the walk).

    python3 tests/check_includes_test.py -v
"""

import os
import subprocess
import sys
import tempfile
import unittest

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import check_includes  # noqa: E402

SCRIPT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "check_includes.py")


def write(root, path, text=""):
    full = os.path.join(root, path)
    os.makedirs(os.path.dirname(full), exist_ok=True)
    with open(full, "w", encoding="utf-8") as f:
        f.write(text)


class CheckIncludesTest(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.root = self.tmp.name
        write(self.root, "mapstore/include/semmap/mapstore/status.h", "#pragma once\n")
        write(self.root, "server/include/semmap/server/server.h",
              '#pragma once\n#include "semmap/mapstore/status.h"\n')
        # Allowed: a library source includes its own public header.
        write(self.root, "mapstore/src/status.cpp", '#include "semmap/mapstore/status.h"\n')
        # Forbidden: the map library reaches up into the server, on line 2.
        write(self.root, "mapstore/src/scan.cpp",
              '#include "semmap/mapstore/status.h"\n#include "semmap/server/server.h"\n')
        # A build folder inside the checkout is not part of the tree.
        write(self.root, "build/proto/gen/semmap/v1/x.cpp", '#include "semmap/server/server.h"\n')

    def tearDown(self):
        self.tmp.cleanup()

    def test_flags_exactly_the_forbidden_include_and_the_stale_exception(self):
        stale = [("clients/cli/plan_command.cpp", "plan_service.h", "issue 15 item 2")]
        problems, count, files = check_includes.check(self.root, exceptions=stale)
        self.assertEqual(files, 4, problems)
        self.assertEqual(count, 4)
        self.assertEqual(len(problems), 2, problems)
        forbidden, gone = problems
        self.assertTrue(forbidden.startswith('mapstore/src/scan.cpp:2: #include '
                                             '"semmap/server/server.h"'), forbidden)
        self.assertIn("semmap_server", forbidden)
        self.assertIn("mapstore/src may include only mapstore/src, semmap_mapstore", forbidden)
        self.assertTrue(gone.startswith("clients/cli/plan_command.cpp:"), gone)
        self.assertIn("plan_service.h", gone)
        self.assertIn("no longer occurs", gone)

    def test_an_exception_that_still_occurs_is_not_a_problem(self):
        present = [("mapstore/src/scan.cpp", "semmap/server/server.h", "a later change")]
        problems, _, _ = check_includes.check(self.root, exceptions=present)
        self.assertEqual(problems, [])

    def test_includes_it_cannot_place_are_problems(self):
        write(self.root, "mapstore/src/label_schema.cpp", '#include "nowhere.h"\n')
        write(self.root, "sim/src/street.cpp", '#include "semmap/mapstore/status.h"\n')
        problems, _, _ = check_includes.check(self.root, exceptions=[
            ("mapstore/src/scan.cpp", "semmap/server/server.h", "a later change")])
        self.assertEqual(len(problems), 2, problems)
        self.assertTrue(problems[0].startswith('mapstore/src/label_schema.cpp:1: #include '
                                               '"nowhere.h" found in no include directory'),
                        problems[0])
        self.assertTrue(problems[1].startswith("sim/src/street.cpp: belongs to no part"),
                        problems[1])

    def test_generated_protobuf_headers_belong_to_their_target(self):
        write(self.root, "proto/semmap/v1/map_service.proto", 'syntax = "proto3";\n')
        write(self.root, "server/src/convert.h", '#include "semmap/v1/map_service.pb.h"\n')
        write(self.root, "planning/traversable/src/traversable.cpp",
              '#include "semmap/v1/map_service.grpc.pb.h"\n')
        problems, _, _ = check_includes.check(self.root, exceptions=[
            ("mapstore/src/scan.cpp", "semmap/server/server.h", "a later change")])
        self.assertEqual(len(problems), 1, problems)
        self.assertTrue(problems[0].startswith("planning/traversable/src/traversable.cpp:1: "
                                               '#include "semmap/v1/map_service.grpc.pb.h" '
                                               "(generated, semmap_proto)"), problems[0])

    def test_the_command_exits_1_naming_the_file_and_line(self):
        r = subprocess.run([sys.executable, "-B", SCRIPT, self.root], capture_output=True,
                           text=True)
        self.assertEqual(r.returncode, 1, r.stdout + r.stderr)
        lines = r.stdout.splitlines()
        self.assertIn('mapstore/src/scan.cpp:2: #include "semmap/server/server.h"', r.stdout)
        # The forbidden include, then every real exception, which this tree does not have.
        self.assertEqual(len(lines), 1 + len(check_includes.EXCEPTIONS), r.stdout)
        self.assertIn("problem(s)", r.stderr)


if __name__ == "__main__":
    unittest.main()
