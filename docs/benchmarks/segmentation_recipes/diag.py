import sys, numpy as np
from pathlib import Path
from cellmap.imageio import read_image
from cellmap.bench.segmentation import read_ground_truth
from cellmap.segmentation_cnn import network_input
from skimage.measure import regionprops
rows=[]
for ds in ["usiigaci-train","usiigaci"]:
    for p in sorted(Path("/work/shared/data",ds).glob("set*/raw.tif"), key=lambda p:int(p.parent.name[3:])):
        im=read_image(p,pixel_size_um=0.87).data.astype(float)
        t=read_ground_truth(p.parent/"instances_ids.png")
        x=network_input(im,pixel_size_um=0.87)
        props=regionprops(t)
        areas=np.array([r.area for r in props])*0.87**2
        minor=np.array([r.minor_axis_length for r in props])*0.87
        major=np.array([r.major_axis_length for r in props])*0.87
        # touching: fraction of cells whose dilation touches another cell
        from scipy import ndimage as ndi
        mx=ndi.maximum_filter(t,3); mn=ndi.minimum_filter(np.where(t>0,t,10**6),3)
        touch=set(np.unique(t[(t>0)&((mx!=t)&(mx>0)|((mn!=t)&(mn<10**6)))]))
        p1,p50,p99=np.percentile(im,[1,50,99])
        flat_mad = None
        rows.append((ds[:5]+" "+p.parent.name, p1,p50,p99,(p99-p1)/p50, len(props), float(np.median(areas)), float(np.median(minor)), float(np.median(major)), (t>0).mean(), len(touch)/max(len(props),1), float(np.percentile(x,1)), float(np.percentile(x,99))))
print(f"{'img':14s} {'p1':>7s} {'p50':>7s} {'p99':>7s} {'rng/med':>7s} {'n':>4s} {'areaµm2':>8s} {'minor':>6s} {'major':>6s} {'fgfrac':>6s} {'touch':>6s} {'x1':>6s} {'x99':>6s}")
for r in rows:
    print(f"{r[0]:14s} {r[1]:7.0f} {r[2]:7.0f} {r[3]:7.0f} {r[4]:7.3f} {r[5]:4d} {r[6]:8.0f} {r[7]:6.1f} {r[8]:6.1f} {r[9]:6.3f} {r[10]:6.2f} {r[11]:6.2f} {r[12]:6.2f}")
import pandas as pd
df=pd.DataFrame(rows,columns="img p1 p50 p99 rr n area minor major fg touch x1 x99".split())
df["ds"]=df.img.str[:5]
print(df.groupby("ds")[["p50","rr","n","area","minor","major","fg","touch","x1","x99"]].median())
