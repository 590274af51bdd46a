"""The early verdict against the full retract and settle, trial by trial: this folder's run (early_verdict on,
the default) against docs/table1/seed10 (made before it existed), same trials. Run from the repository root."""
import json, statistics, collections
def load(p):
    out={}
    for l in open(p):
        r=json.loads(l)
        if r.get("kind")=="trial" and r.get("policy","scripted")=="scripted":
            out[(r["cell"],r["index"])]=r
    return out
a=load("docs/table1/seed10/table1.journal.jsonl"); b=load("docs/table1/early-verdict-seed10/table1.journal.jsonl")
diff=[]; per=collections.defaultdict(lambda:[0,0,0]); dt=[]
for k,rb in b.items():
    ra=a[k]; assert ra["seed"]==rb["seed"]
    x=(ra["result"]["is_success"],ra["result"]["failure_mode"]); y=(rb["result"]["is_success"],rb["result"]["failure_mode"])
    per[k[0]][0]+=1; per[k[0]][1]+=x[0]; per[k[0]][2]+=y[0]
    if x!=y: diff.append((k,x,y))
    dt.append(ra["result"]["trial_time_s"]-rb["result"]["trial_time_s"])
    same_other = all(ra["result"][f]==rb["result"][f] for f in ("steps","peak_strain","rim_found"))
    if not same_other: diff.append((k,"other fields differ"))
print(len(b),"trials compared;",len(diff),"differ",diff[:5])
for c,(n,s1,s2) in per.items(): print(f"  {c}: {n} trials, full settle {s1} successes, early verdict {s2}")
print("trial_time_s shorter by median %.2f s (min %.2f, max %.2f)"%(statistics.median(dt),min(dt),max(dt)))
wa=sum(a[k]["result"]["wall_time_s"] for k in b); wb=sum(b[k]["result"]["wall_time_s"] for k in b)
print("summed trial wall time: full settle %.0f s (committed run, other day/load), early %.0f s"%(wa,wb))
