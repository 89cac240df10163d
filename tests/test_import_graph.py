"""Imports run one way: clients/ -> services/ is never taken, the core (dance/) imports neither,
and the client SDK imports only what its extra installs. Checked on the source, without importing it."""

from __future__ import annotations

import ast
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FIRST_PARTY = ("flowdance_client", "dance", "services", "clients", "bench")
# The `client` extra of pyproject.toml, as the names these distributions import under.
CLIENT_EXTRA = ("httpx", "numpy", "google.protobuf", "websockets")


def imported_modules(path: Path) -> set[str]:
    """Absolute module names that the file imports anywhere (top level or inside functions)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def imports_of(package: str) -> dict[str, set[str]]:
    """Every module of ``package`` (relative path) -> what it imports."""
    return {str(path.relative_to(ROOT)): imported_modules(path) for path in sorted((ROOT / package).rglob("*.py"))}


def offenders(package: str, forbidden: tuple[str, ...]) -> list[str]:
    return [
        f"{module} imports {name}"
        for module, names in imports_of(package).items()
        for name in sorted(names)
        if name.split(".")[0] in forbidden
    ]


def test_the_packages_exist_where_this_test_looks():
    for package in FIRST_PARTY:
        assert (ROOT / package / "__init__.py").is_file(), package


@pytest.mark.parametrize(("package", "forbidden"), [
    ("dance", ("clients", "services", "flowdance_client", "bench")),
    ("services", ("clients", "bench")),
    ("flowdance_client", ("clients", "services", "dance", "bench")),
    ("clients", ("services", "bench")),
])
def test_no_package_imports_against_the_flow(package, forbidden):
    assert offenders(package, forbidden) == []


def test_the_reward_service_does_not_import_the_flow_service():
    assert [f"{m} imports {n}" for m, ns in imports_of("services/reward").items() for n in ns if n.startswith("services.flow")] == []
    assert [f"{m} imports {n}" for m, ns in imports_of("services/flow").items() for n in ns if n.startswith("services.reward")] == []


def test_the_client_sdk_needs_only_its_extra():
    def allowed(name: str) -> bool:
        top = name.split(".")[0]
        return top in sys.stdlib_module_names or top in ("flowdance_client", "__future__") or any(
            name == dist or name.startswith(f"{dist}.") for dist in CLIENT_EXTRA
        )

    outside = [f"{module} imports {name}" for module, names in imports_of("flowdance_client").items() for name in sorted(names) if not allowed(name)]
    assert outside == []


# The optional extra `ray`: only these import Ray, and nothing else imports them, so the services
# and the trainer run without Ray installed.
RAY_MODULES = ("services/cluster/", "clients/rl/ray_train.py")
# The benchmark of the Ray path, run only with the extra installed.
RAY_BENCH = "bench/ray_serve.py"


def test_only_the_ray_modules_import_ray_and_nothing_imports_them():
    importers = [f"{m} imports {n}" for package in FIRST_PARTY for m, ns in imports_of(package).items() for n in ns
                 if n.split(".")[0] == "ray" and not m.startswith((*RAY_MODULES, RAY_BENCH))]
    assert importers == []
    users = [f"{m} imports {n}" for package in FIRST_PARTY for m, ns in imports_of(package).items() for n in ns
             if (n.startswith("services.cluster") or n == "clients.rl.ray_train") and not m.startswith(RAY_MODULES) and not m.startswith("bench/")]
    assert users == []
    assert (ROOT / "services" / "cluster" / "app.py").is_file() and (ROOT / RAY_MODULES[1]).is_file()
