"""Chooses the committed seeds of a fuzz target (docs/fuzzing.md).

usage: python3 fuzz/pick_seeds.py TARGET MAX_FILES [ROUNDS]   (after `cargo fuzz build`)

fuzz/corpus/TARGET keeps its gen-*/regress-* seeds and gains, in a few rounds, the inputs of
fuzz/work/TARGET (what the fuzzer found; not committed) that add the most coverage after those
already kept: libFuzzer's merge runs the first directory (the seeds kept so far) first, and its
control file lists the new edges of each input. Inputs other than gen-*, regress-*, cov-* found
in the corpus directory are moved to fuzz/work/TARGET first.
"""

import collections
import os
import shutil
import subprocess
import sys
import tempfile

t, cap = sys.argv[1], int(sys.argv[2])
rounds = int(sys.argv[3]) if len(sys.argv) > 3 else 3
root = os.path.dirname(os.path.abspath(__file__))
corpus, work = os.path.join(root, 'corpus', t), os.path.join(root, 'work', t)
os.makedirs(work, exist_ok=True)
for f in os.listdir(corpus):
    if not f.startswith(('gen-', 'regress-', 'cov-')):
        shutil.move(os.path.join(corpus, f), os.path.join(work, f))
lib = os.path.join(os.path.dirname(root), '.deps', 'libtorch', 'lib')
env = dict(os.environ, LD_LIBRARY_PATH=lib)
binary = os.path.join(root, 'target', 'x86_64-unknown-linux-gnu', 'release', t)


scratch = tempfile.mkdtemp(prefix=f'pick-seeds-{t}-')


def merge():
    init = os.path.join(scratch, 'init')
    shutil.rmtree(init, ignore_errors=True); shutil.copytree(corpus, init)
    ctl = os.path.join(scratch, 'ctl')
    if os.path.exists(ctl): os.remove(ctl)
    subprocess.run(['nice', '-n', '10', binary, '-merge=1', f'-merge_control_file={ctl}', '-rss_limit_mb=4096', init, work],
                   env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lines = open(ctl).read().split('\n')
    n = int(lines[0]); files = lines[2:2 + n]
    gain = collections.Counter()
    for l in lines[2 + n:]:
        p = l.split()
        if len(p) >= 2 and p[0] == 'COV':
            gain[int(p[1])] += len(p) - 2
    isinit = [os.path.dirname(f) == init for f in files]
    return files, gain, isinit


for r in range(rounds):
    files, gain, isinit = merge()
    have = sum(gain[i] for i in range(len(files)) if isinit[i])
    left = cap - sum(isinit)
    k = -(-left // (rounds - r)) if left > 0 else 0
    pick = sorted((i for i in range(len(files)) if not isinit[i] and gain[i] > 0), key=lambda i: -gain[i])[:k]
    for i in pick:
        shutil.copy(files[i], os.path.join(corpus, 'cov-' + os.path.basename(files[i])[:16]))
    print(f'{t} round {r}: kept seeds cover {have} of {sum(gain.values())} edges; +{len(pick)} (gains {[gain[i] for i in pick]})')
files, gain, isinit = merge()
print(f'{t} final: {len(os.listdir(corpus))} seeds cover {sum(gain[i] for i in range(len(files)) if isinit[i])} of {sum(gain.values())} edges seen')
