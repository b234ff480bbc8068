"""A self-contained HTML viewer (no network, no library): body mesh and input points over time,
with a timeline scrubber, play/pause, adjustable playback fps and mouse orbit."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import numpy as np

from primocap.io.atomic import write_text_atomic


def _b64(a: np.ndarray, dtype) -> str:
    return base64.b64encode(np.ascontiguousarray(a, dtype=dtype).tobytes()).decode()


def write_viewer(
    path: Path,
    timestamps: np.ndarray,
    vertices: np.ndarray,
    faces: np.ndarray,
    points: list[np.ndarray] | None = None,
    point_times: np.ndarray | None = None,
    title: str = "primocap",
    force: bool = True,
) -> Path:
    """Write the viewer page. vertices (T, V, 3) metres at ``timestamps``; points: clouds at ``point_times``."""
    data = {
        "title": title,
        "t": np.asarray(timestamps, float).tolist(),
        "V": int(vertices.shape[1]),
        "verts": _b64(vertices, np.float32),
        "faces": _b64(faces, np.int32),
        "pt": [] if point_times is None else np.asarray(point_times, float).tolist(),
        "pts": [] if points is None else [_b64(p, np.float32) for p in points],
    }
    html = _TEMPLATE.replace("__DATA__", json.dumps(data)).replace("__TITLE__", title)
    return write_text_atomic(path, html, force=force)


_TEMPLATE = r"""<!doctype html>
<html><head><meta charset="utf-8"><title>__TITLE__</title>
<style>body{margin:0;font:13px sans-serif;background:#fff}#bar{padding:6px;display:flex;gap:8px;align-items:center}
canvas{display:block}#slider{flex:1}</style></head>
<body><div id="bar"><button id="play">pause</button><input id="slider" type="range" min="0" value="0">
<span id="time">0.00 s</span> fps <input id="fps" type="number" value="30" min="1" max="120" style="width:4em"></div>
<canvas id="c" width="900" height="640"></canvas>
<script>
const D = __DATA__;
function f32(b){const s=atob(b);const u=new Uint8Array(s.length);for(let i=0;i<s.length;i++)u[i]=s.charCodeAt(i);return new Float32Array(u.buffer);}
function i32(b){const s=atob(b);const u=new Uint8Array(s.length);for(let i=0;i<s.length;i++)u[i]=s.charCodeAt(i);return new Int32Array(u.buffer);}
const V=D.V, T=D.t.length, verts=f32(D.verts), faces=i32(D.faces), F=faces.length/3;
const pts=D.pts.map(f32);
const cv=document.getElementById('c'), ctx=cv.getContext('2d');
const slider=document.getElementById('slider'); slider.max=T-1;
let frame=0, playing=true, yaw=0.0, pitch=0.15, last=performance.now(), acc=0;
let cx=0,cy=0,cz=0; {let n=0;for(let i=0;i<verts.length;i+=3){cx+=verts[i];cy+=verts[i+1];cz+=verts[i+2];n++;}cx/=n;cy/=n;cz/=n;}
function project(x,y,z){x-=cx;y-=cy;z-=cz;const c=Math.cos(yaw),s=Math.sin(yaw);let X=c*x-s*y,Y=s*x+c*y;
 const cp=Math.cos(pitch),sp=Math.sin(pitch);let Z=cp*z-sp*Y;Y=sp*z+cp*Y;const k=cv.height/3.2;return [cv.width/2+X*k,cv.height/2-Z*k,Y];}
function nearestPts(t){if(!D.pt.length)return -1;let b=0;for(let i=1;i<D.pt.length;i++)if(Math.abs(D.pt[i]-t)<Math.abs(D.pt[b]-t))b=i;return Math.abs(D.pt[b]-t)<0.06?b:-1;}
function draw(){ctx.fillStyle='#fff';ctx.fillRect(0,0,cv.width,cv.height);
 const o=frame*V*3, P=new Float32Array(V*3);
 for(let v=0;v<V;v++){const p=project(verts[o+3*v],verts[o+3*v+1],verts[o+3*v+2]);P[3*v]=p[0];P[3*v+1]=p[1];P[3*v+2]=p[2];}
 const order=new Array(F);const depth=new Float32Array(F);
 for(let f=0;f<F;f++){order[f]=f;depth[f]=P[3*faces[3*f]+2]+P[3*faces[3*f+1]+2]+P[3*faces[3*f+2]+2];}
 order.sort((a,b)=>depth[b]-depth[a]);
 for(const f of order){const a=faces[3*f],b=faces[3*f+1],c=faces[3*f+2];
  const ux=P[3*b]-P[3*a],uy=P[3*b+1]-P[3*a+1],vx=P[3*c]-P[3*a],vy=P[3*c+1]-P[3*a+1];const cr=ux*vy-uy*vx;
  const l=Math.min(1,0.25+Math.abs(cr)/(Math.hypot(ux,uy)*Math.hypot(vx,vy)+1e-9));
  ctx.fillStyle=`rgb(${Math.round(90+110*l)},${Math.round(120+120*l)},${Math.round(90+100*l)})`;
  ctx.beginPath();ctx.moveTo(P[3*a],P[3*a+1]);ctx.lineTo(P[3*b],P[3*b+1]);ctx.lineTo(P[3*c],P[3*c+1]);ctx.closePath();ctx.fill();}
 const k=nearestPts(D.t[frame]);
 if(k>=0){ctx.fillStyle='rgba(30,90,220,0.85)';const q=pts[k];for(let i=0;i<q.length;i+=3){const p=project(q[i],q[i+1],q[i+2]);ctx.fillRect(p[0]-1.5,p[1]-1.5,3,3);}}
 document.getElementById('time').textContent=D.t[frame].toFixed(2)+' s';slider.value=frame;
 document.body.dataset.frame=frame;document.body.dataset.ready='1';}
function tick(now){const fps=Math.max(1,+document.getElementById('fps').value||30);acc+=now-last;last=now;
 if(playing&&acc>1000/fps){frame=(frame+1)%T;acc=0;draw();}requestAnimationFrame(tick);}
slider.oninput=()=>{frame=+slider.value;draw();};
document.getElementById('play').onclick=(e)=>{playing=!playing;e.target.textContent=playing?'pause':'play';};
let drag=null;cv.onmousedown=e=>drag=[e.clientX,e.clientY];window.onmouseup=()=>drag=null;
window.onmousemove=e=>{if(!drag)return;yaw+=(e.clientX-drag[0])*0.01;pitch+=(e.clientY-drag[1])*0.01;drag=[e.clientX,e.clientY];draw();};
const q=new URLSearchParams(location.search);if(q.has('frame')){frame=Math.min(T-1,+q.get('frame'));playing=false;document.getElementById('play').textContent='play';}
draw();requestAnimationFrame(tick);
</script></body></html>
"""
