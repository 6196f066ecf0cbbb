import sys, numpy as np
from pathlib import Path
from scipy import ndimage as ndi
from cellmap.segmentation_flows import labels_from_flows, resolve_flow_settings
from cellmap.segmentation_learned import resample_labels
import json; S=json.loads(sys.argv[2])
tot=np.zeros(6,int)
for p in sorted(Path(sys.argv[1]).glob('*.npz')):
    d=np.load(p); maps,truth=d['maps'],d['truth']
    pred=resample_labels(labels_from_flows(maps,S),truth.shape)
    # true cells by the pred label under their centroid... use overlap: majority pred for each true
    t_ids=np.unique(truth[truth>0]); p_ids=np.unique(pred[pred>0])
    # IoU-based matching counts
    pairs=np.stack([truth.ravel(),pred.ravel()],1); m=(pairs[:,0]>0)&(pairs[:,1]>0)
    u,c=np.unique(pairs[m],axis=0,return_counts=True)
    ta=dict(zip(*np.unique(truth[truth>0],return_counts=True))); pa=dict(zip(*np.unique(pred[pred>0],return_counts=True)))
    # a true cell is "covered" by pred q if overlap > 0.5 of the true cell... count a merge: pred q with >=2 true cells each >50% inside q
    inside={}
    for (t,q),n in zip(u,c):
        if n>0.5*ta[t]: inside.setdefault(q,[]).append(t)
    merged=sum(len(v) for v in inside.values() if len(v)>=2)
    # split: true cell t with >=2 preds each having >50% of their area in t
    own={}
    for (t,q),n in zip(u,c):
        if n>0.5*pa[q]: own.setdefault(t,[]).append(q)
    split=sum(1 for v in own.values() if len(v)>=2)
    cov=set(t for v in inside.values() for t in v)|set(own)
    missed=len([t for t in t_ids if t not in cov])
    fp=len([q for q in p_ids if q not in inside and not any(q in v for v in own.values())])
    row=np.array([len(t_ids),len(p_ids),merged,split,missed,fp]); tot+=row
    print(p.stem,*row)
print("total true,pred,merged_true_cells,split_true_cells,missed,fp:",*tot)
