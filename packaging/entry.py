"""Entry point of the frozen app: the `bronchoconsole` command line, every role in one executable.

A frozen app has no separate Python, so `demo` starts its simulator as this same executable with
the `sim` subcommand (console.simproc.self_command). `bench` also starts helper processes as
`sys.executable -c CODE`; for those, `-c` is handled here the way python handles it.
"""

import sys

if __name__ == "__main__":
    if getattr(sys, "frozen", False) and len(sys.argv) > 2 and sys.argv[1] == "-c":
        code = sys.argv[2]
        sys.argv = ["-c", *sys.argv[3:]]
        exec(compile(code, "<string>", "exec"), {"__name__": "__main__"})
        sys.exit(0)

    from console.cli import main

    sys.exit(main())
