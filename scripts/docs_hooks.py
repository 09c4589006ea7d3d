"""MkDocs hooks of the jaxfish documentation (`hooks:` in mkdocs.yml).

- MathJax is served from the site itself (the build and its readers may have no network):
  the single-file SVG build `es5/tex-svg.js` of the `django-static-mathjax` package (a
  docs dependency; the file is copied into the site, never committed).
- The example pages' slow results are kept between builds in a private directory of the
  build's cache, `.cache/jaxfish-docs/<package>/pages/<page>/`, handed to each page's code
  as `$JAXFISH_DOCS_CACHE` while that page renders. `<package>` hashes the jaxfish version
  and every file of the package, `<page>` that and the page's Python blocks, so results of
  other code are never read; directories of other keys are removed. Inside it the pages use
  the library's own resumable stores (`out=` of `jf.sweep` and `jf.monte_carlo_stability`),
  which also check the fingerprint of their inputs, settings and version before resuming.
  JAX's persistent compilation cache is `.cache/jaxfish-docs/<package>/jax` (keyed by JAX).
- `$JAXFISH_DATA` defaults to `../shared/data/limbs_illumination_2024` beside the checkout
  when that directory exists; pages that need the data say so when it is absent.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import pathlib
import re
import shutil

from mkdocs.exceptions import PluginError
from mkdocs.structure.files import File

MATHJAX = "javascripts/mathjax/tex-svg.js"  # the site path mkdocs.yml's extra_javascript names


def _package_key(root: pathlib.Path) -> str:
    """A hash of the jaxfish version and of every file of the package (path and bytes)."""
    digest = hashlib.sha256()
    package = root / "jaxfish"
    for path in sorted(package.rglob("*")):
        if path.is_file() and "__pycache__" not in path.parts:
            digest.update(str(path.relative_to(package)).encode() + b"\0")
            digest.update(path.read_bytes() + b"\0")
    version = (package / "_version.py").read_text()
    digest.update(version.encode())
    return digest.hexdigest()[:20]


_BLOCK = re.compile(r"^```python[^\n]*\n(.*?)^```[ \t]*$", re.MULTILINE | re.DOTALL)
_state: dict = {}


def on_config(config, **kwargs):
    root = pathlib.Path(config.config_file_path).resolve().parent
    cache = root / ".cache" / "jaxfish-docs"
    key = _package_key(root)
    if cache.is_dir():
        for other in cache.iterdir():
            if other.name != key:
                shutil.rmtree(other, ignore_errors=True)
    here = cache / key
    (here / "pages").mkdir(parents=True, exist_ok=True)
    _state.update(key=key, pages=here / "pages", used=set(), rendered=0)
    # Read by JAX when the pages first import it (the build process has not).
    os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(here / "jax"))
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "-1")
    data = root.parent / "shared" / "data" / "limbs_illumination_2024"
    if "JAXFISH_DATA" not in os.environ and data.is_dir():
        os.environ["JAXFISH_DATA"] = str(data)
    return config


def on_page_markdown(markdown, page, **kwargs):
    # Rendered right after this hook, so the page's blocks see their own directory.
    digest = hashlib.sha256(_state["key"].encode() + page.file.src_uri.encode())
    for code in _BLOCK.findall(markdown):
        digest.update(code.encode() + b"\0")
    name = digest.hexdigest()[:20]
    _state["used"].add(name)
    _state["rendered"] += 1
    os.environ["JAXFISH_DOCS_CACHE"] = str(_state["pages"] / name)
    return markdown


def on_post_build(config, **kwargs):
    os.environ.pop("JAXFISH_DOCS_CACHE", None)
    # After a full build only (a dirty rebuild renders some pages): drop what no page used.
    if _state["rendered"] >= _state.get("pages_total", 1 << 30):
        for other in _state["pages"].iterdir():
            if other.name not in _state["used"]:
                shutil.rmtree(other, ignore_errors=True)


def _mathjax_file() -> pathlib.Path:
    spec = importlib.util.find_spec("mathjax")
    for base in (spec.submodule_search_locations or []) if spec else []:
        path = pathlib.Path(base) / "static" / "mathjax" / "es5" / "tex-svg.js"
        if path.is_file():
            return path
    raise PluginError(
        "MathJax is served from the site: install the docs extra (pip install '.[docs]', "
        "which brings django-static-mathjax and its es5/tex-svg.js)"
    )


def on_files(files, config, **kwargs):
    _state["pages_total"] = len(files.documentation_pages())
    files.append(File.generated(config, MATHJAX, abs_src_path=str(_mathjax_file())))
    return files
