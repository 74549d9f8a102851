"""The README's Python snippets run as they are written (each in a fresh interpreter)."""

from pathlib import Path
import re
import subprocess
import sys

import pytest

ROOT = Path(__file__).resolve().parents[1]
SNIPPETS = re.findall(r'```python\n(.*?)```', (ROOT / 'README.md').read_text(), re.DOTALL)


def test_the_readme_has_python_snippets():
    assert len(SNIPPETS) >= 3


@pytest.mark.parametrize('snippet', SNIPPETS, ids=[f'snippet{i}' for i in range(len(SNIPPETS))])
def test_readme_snippet_runs(snippet):
    result = subprocess.run([sys.executable, '-c', snippet], cwd=ROOT, capture_output=True,
                            text=True, timeout=600,
                            env={'OPENBLAS_NUM_THREADS': '1', 'PATH': '/usr/bin:/bin',
                                 'HOME': str(Path.home())})
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.strip()
