#!/usr/bin/env python3
"""Import-cycle check for the rpeod library (Python standard library only).

usage: check_modules.py [--src DIR] [--graph] [--self-test]

Reads every `.rs` file of the library under src/ (not the binary's main.rs and cli/), resolves
each module reference in code (`use crate::...`, `crate::x::...` in expressions and types,
`super::` and `self::` paths, paths through a child module, re-exports such as
`pub use engine::Engine`, inline `mod name { ... }` blocks, whose paths start from them) to the
file that defines it, and reports:

  - cycles between top-level modules (src/<name>.rs or src/<name>/), and
  - cycles between sibling files inside each module folder (e.g. detector/plan <-> kernels);
    a folder's mod.rs is its facade and is left out of its own folder's graph.

Comments, string literals and `#[cfg(test)]` items are skipped: a test may reach anywhere, and
the library's dependency graph is what the layering is about. Each cycle is printed with the
references that make it (file:line and the path written there). Exit status 1 when a cycle is
found that ALLOWED below does not list; --graph also prints every top-level edge.
"""
import argparse
import os
import re
import sys
from collections import defaultdict

# Cycles tolerated for now: (folder, the modules of one strongly connected component) -> why, and
# what removes it. The folder is '' for top-level modules. Keep this empty where possible; an entry
# whose cycle is gone is reported so it can be deleted.
ALLOWED = {
}

IDENT = re.compile(r'[A-Za-z_][A-Za-z0-9_]*')
INLINE_MOD = re.compile(r'\bmod\s+([A-Za-z_][A-Za-z0-9_]*)\s*\{')


def inline_modules(code):
    """(start, end, name) of every inline `mod name { ... }` in a file, outer ones first."""
    spans = []
    for m in INLINE_MOD.finditer(code):
        depth, j = 0, m.end() - 1
        while j < len(code):
            if code[j] == '{':
                depth += 1
            elif code[j] == '}':
                depth -= 1
                if depth == 0:
                    j += 1
                    break
            j += 1
        spans.append((m.start(), j, m.group(1)))
    return spans


def scope_at(spans, pos):
    """The inline modules (outermost first) that the position `pos` of a file is inside."""
    return tuple(name for start, end, name in spans if start < pos < end)


def strip_code(text):
    """The text with comments, string and char literals blanked (newlines kept for line numbers)."""
    out = []
    i, n = 0, len(text)
    while i < n:
        c = text[i]
        nxt = text[i + 1] if i + 1 < n else ''
        if c == '/' and nxt == '/':
            j = text.find('\n', i)
            j = n if j < 0 else j
            out.append(' ' * (j - i))
            i = j
        elif c == '/' and nxt == '*':
            depth, j = 1, i + 2
            while j < n and depth:
                if text.startswith('/*', j):
                    depth, j = depth + 1, j + 2
                elif text.startswith('*/', j):
                    depth, j = depth - 1, j + 2
                else:
                    j += 1
            out.append(re.sub(r'[^\n]', ' ', text[i:j]))
            i = j
        elif c == 'r' and re.match(r'r#*"', text[i:i + 10]) and not (i and (text[i - 1].isalnum() or text[i - 1] == '_')):
            hashes = re.match(r'r(#*)"', text[i:]).group(1)
            end = text.find('"' + hashes, i + 2 + len(hashes))
            end = n if end < 0 else end + 1 + len(hashes)
            out.append(re.sub(r'[^\n]', ' ', text[i:end]))
            i = end
        elif c == '"':
            j = i + 1
            while j < n and text[j] != '"':
                j += 2 if text[j] == '\\' else 1
            out.append(re.sub(r'[^\n]', ' ', text[i:j + 1]))
            i = j + 1
        elif c == "'":
            # A char literal ('a', '\n', '\u{..}'), not a lifetime ('a without a closing quote).
            m = re.match(r"'(\\u\{[0-9a-fA-F]+\}|\\.|[^\\'])'", text[i:i + 12])
            if m:
                out.append(' ' * len(m.group(0)))
                i += len(m.group(0))
            else:
                out.append(c)
                i += 1
        else:
            out.append(c)
            i += 1
    return ''.join(out)


def blank_cfg_test(code):
    """Blanks `#[cfg(test)]` items (a `mod tests { ... }`, a `use`, a fn) so test-only paths do not count."""
    out = list(code)
    for m in re.finditer(r'#\s*\[\s*cfg\s*\(\s*test\s*\)\s*\]', code):
        j = m.end()
        depth = 0
        while j < len(code):
            ch = code[j]
            if ch == '{':
                depth += 1
            elif ch == '}':
                depth -= 1
                if depth == 0:
                    j += 1
                    break
            elif ch == ';' and depth == 0:
                j += 1
                break
            j += 1
        for k in range(m.start(), j):
            if out[k] != '\n':
                out[k] = ' '
    return ''.join(out)


def module_path(rel):
    """src-relative file path -> module path as a tuple (`detector/plan.rs` -> ('detector', 'plan'))."""
    parts = rel[:-3].split(os.sep)
    if parts[-1] in ('mod', 'lib'):
        parts = parts[:-1]
    return tuple(parts)


def parse_use_tree(code, i):
    """Parses a path (segments, `::`, `{...}` groups) starting at code[i]; yields (segments, end)."""
    results = []

    def tree(i, prefix):
        segs = list(prefix)
        while True:
            while i < len(code) and code[i] in ' \t\n':
                i += 1
            if i < len(code) and code[i] == '{':
                i += 1
                while True:
                    while i < len(code) and code[i] in ' \t\n,':
                        i += 1
                    if i >= len(code) or code[i] == '}':
                        return i + 1
                    i = tree(i, segs)
            m = IDENT.match(code, i)
            if not m:
                results.append(tuple(segs))
                return i
            segs.append(m.group(0))
            i = m.end()
            while i < len(code) and code[i] in ' \t\n':
                i += 1
            if code.startswith('::', i):
                i += 2
                continue
            results.append(tuple(segs))
            return i

    end = tree(i, [])
    return results, end


class Crate:
    def __init__(self, src):
        self.src = src
        self.files = {}  # module path -> (rel path, code)
        for root, dirs, names in os.walk(src):
            dirs.sort()
            for name in sorted(names):
                if not name.endswith('.rs'):
                    continue
                full = os.path.join(root, name)
                rel = os.path.relpath(full, src)
                if rel == 'main.rs' or rel.split(os.sep)[0] in ('cli', 'bin'):
                    continue
                with open(full, encoding='utf-8') as f:
                    code = blank_cfg_test(strip_code(f.read()))
                self.files[module_path(rel)] = (rel.replace(os.sep, '/'), code)
        self.modules = set(self.files)
        self.children = defaultdict(set)
        for m in self.modules:
            if m:
                self.children[m[:-1]].add(m[-1])
        # Inline modules (`mod device { ... }` inside a file): their items are the file's, but
        # paths written inside them start from them (`super::` is the file's module).
        self.inline = {m: inline_modules(code) for m, (_, code) in self.files.items()}
        for m, spans in self.inline.items():
            for start, _, name in spans:
                self.children[m + scope_at(spans, start)].add(name)
        self.reexports = {m: self._reexports(m, code) for m, (_, code) in self.files.items()}

    def _reexports(self, mod, code):
        """`pub use a::b::Name;` in `mod` -> {Name: resolved path}; names from an external crate
        (or an item the tool cannot place) are left out."""
        names = {}
        for m in re.finditer(r'\bpub(\s*\([^)]*\))?\s+use\s+', code):
            scope = scope_at(self.inline[mod], m.start())
            paths, _ = parse_use_tree(code, m.end())
            for p in paths:
                if len(p) >= 2 and p[-1] != 'self':
                    target = self.absolute(mod, p, scope)
                    if target is not None:
                        names[p[-1]] = target
        return names

    def absolute(self, mod, path, scope=()):
        """A path written in module `mod` (inside its inline modules `scope`), made absolute (a
        tuple from the crate root)."""
        path = list(path)
        if not path:
            return None
        if path[0] == 'crate':
            return tuple(path[1:])
        mod = tuple(mod) + tuple(scope)
        base = list(mod)
        if path[0] == 'self':
            return tuple(base + path[1:])
        if path[0] == 'super':
            while path and path[0] == 'super':
                if not base:
                    return None
                base.pop()
                path.pop(0)
            return tuple(base + path)
        if path[0] in self.children.get(tuple(mod), ()):
            return tuple(base + path)
        return None  # an external crate or a local item

    def resolve(self, path, depth=0):
        """The module (file) an absolute path lands in, following re-exports."""
        if path is None:
            return None
        k = len(path)
        while k > 0 and tuple(path[:k]) not in self.modules:
            k -= 1
        mod = tuple(path[:k])
        if k < len(path) and depth < 8 and path[k] in self.reexports.get(mod, {}):
            target = self.reexports[mod][path[k]]
            deeper = self.resolve(tuple(target) + tuple(path[k + 1:]), depth + 1)
            if deeper is not None:
                return deeper
        return mod

    def references(self):
        """(from module, to module, file, line, written path) for every in-crate reference."""
        refs = []
        start = re.compile(r'(?<![A-Za-z0-9_:])(crate|super|self|[a-z_][a-z0-9_]*)\s*::')
        for mod, (rel, code) in sorted(self.files.items()):
            for m in start.finditer(code):
                first = m.group(1)
                scope = scope_at(self.inline[mod], m.start())
                local_children = self.children.get(mod + scope, set())
                if first not in ('crate', 'super', 'self') and first not in local_children:
                    continue
                paths, _ = parse_use_tree(code, m.start())
                line = code.count('\n', 0, m.start()) + 1
                for p in paths:
                    target = self.resolve(self.absolute(mod, p, scope))
                    if target is None or target == mod:
                        continue
                    refs.append((mod, target, rel, line, '::'.join(p)))
        return refs


def sccs(nodes, edges):
    """Tarjan's strongly connected components with more than one node."""
    index, low, stack, on, out = {}, {}, [], set(), []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(nodes):
        if v not in index:
            visit(v)
    return out


def report(folder, edges, evidence, seen):
    """Prints the cycles of one graph; returns the list of unallowed components."""
    title = f'{folder}/' if folder else 'top-level modules'
    nodes = set(edges) | {w for ws in edges.values() for w in ws}
    bad = []
    for comp in sccs(nodes, edges):
        key = (folder, frozenset(comp))
        seen.add(key)
        allowed = ALLOWED.get(key)
        why = f' (allowed for now: {allowed})' if allowed else ''
        print(f'{"cycle" if allowed else "CYCLE"} in {title}: {" <-> ".join(comp)}{why}')
        inside = set(comp)
        for a in comp:
            for b in sorted(edges.get(a, ())):
                if b in inside:
                    ev = evidence[(a, b)]
                    shown = ', '.join(f'{f}:{ln} {p}' for f, ln, p in ev[:3])
                    more = f' (+{len(ev) - 3} more)' if len(ev) > 3 else ''
                    print(f'  {a} -> {b}: {shown}{more}')
        if not allowed:
            bad.append(comp)
    return bad


def self_test():
    """Resolution cases on a small generated crate (CI runs it): an inline module re-exported
    without `self::`, paths written inside it (its `super::` is the file's module), and a
    re-export from an external crate."""
    import tempfile
    files = {
        'lib.rs': 'pub mod a;\npub mod b;\n',
        'a/mod.rs': 'pub mod cam;\npub struct E;\n',
        'a/cam.rs': 'pub use device::Dev;\npub use serde::Serialize;\n'
                    'mod device {\n    use super::super::E;\n    use crate::b::B;\n'
                    '    pub struct Dev;\n}\n',
        'b.rs': 'pub struct B;\npub fn f(_: crate::a::cam::Dev) {}\n',
    }
    with tempfile.TemporaryDirectory() as d:
        for rel, text in files.items():
            os.makedirs(os.path.dirname(os.path.join(d, rel)), exist_ok=True)
            with open(os.path.join(d, rel), 'w', encoding='utf-8') as f:
                f.write(text)
        crate = Crate(d)
        got = {(frm, to, p) for frm, to, _, _, p in crate.references()}
    want = {
        (('a', 'cam'), ('a',), 'super::super::E'),
        (('a', 'cam'), ('b',), 'crate::b::B'),
        (('b',), ('a', 'cam'), 'crate::a::cam::Dev'),
    }
    assert want <= got, f'missing {want - got} in {got}'
    assert not any(to == () for _, to, _ in got), got
    assert crate.reexports[('a', 'cam')] == {'Dev': ('a', 'cam', 'device', 'Dev')}, crate.reexports
    print('check_modules self-test: ok')
    return 0


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--src', default=os.path.join(here, '..', 'src'))
    ap.add_argument('--graph', action='store_true', help='also print every top-level edge')
    ap.add_argument('--self-test', action='store_true', help='check the resolver on a small generated crate')
    a = ap.parse_args()
    if a.self_test:
        return self_test()
    crate = Crate(a.src)
    refs = crate.references()

    top = defaultdict(set)
    top_ev = defaultdict(list)
    inner = defaultdict(lambda: defaultdict(set))  # folder -> child -> children
    inner_ev = defaultdict(lambda: defaultdict(list))
    for frm, to, rel, line, text in refs:
        if frm and to and frm[0] != to[0]:
            top[frm[0]].add(to[0])
            top_ev[(frm[0], to[0])].append((rel, line, text))
        # Sibling files of each folder both lie under (the deepest common ancestor).
        k = 0
        while k < min(len(frm), len(to)) and frm[k] == to[k]:
            k += 1
        if k < len(frm) and k < len(to):
            folder = frm[:k]
            inner[folder][frm[k]].add(to[k])
            inner_ev[folder][(frm[k], to[k])].append((rel, line, text))

    if a.graph:
        for m in sorted(top):
            print(f'{m} -> {", ".join(sorted(top[m]))}')
    seen = set()
    bad = report('', top, top_ev, seen)
    for folder in sorted(f for f in inner if f):
        bad += report('/'.join(folder), inner[folder], inner_ev[folder], seen)
    for folder, comp in sorted(set(ALLOWED) - seen, key=str):
        print(f'note: the allowed cycle {" <-> ".join(sorted(comp))} in {folder or "top-level modules"} '
              'is gone; delete its ALLOWED entry')
    print(f'{len(crate.files)} files, {len(refs)} in-crate references, '
          f'{sum(len(v) for v in top.values())} top-level edges, {len(bad)} cycle(s) not allowed')
    return 1 if bad else 0


if __name__ == '__main__':
    sys.exit(main())
