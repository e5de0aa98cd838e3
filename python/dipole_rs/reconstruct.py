"""Surface reconstruction from an oriented cloud: screened Poisson through PyMeshLab.

PyMeshLab (``pip install "dipole-rs[mesh]"``) runs Kazhdan and Hoppe's screened Poisson
reconstruction (2013). Poisson always returns a closed surface, so where the cloud is open (a
scan of one side, a missing bottom) it adds a smooth, unsupported shell. Each output vertex
carries Poisson's sampling-density estimate, in octree levels (log base 4 of the samples per
unit area, roughly); the shell lies far from the samples, where that density is low, and is
trimmed away.

How far below the typical density to cut was measured on clouds sampled from the repository's
meshes (Chamfer distance to the true mesh, 15k points, clean and 0.3%/0.6% noise with tenfold
density changes): a fixed quantile, as in Open3D's tutorial, cannot serve both kinds of cloud
(a quantile that removes the shell of an open cloud, 5-10% of the vertices, cuts holes in a
closed one, where every vertex is supported), while a cut at a fixed number of levels below
the median vertex density does: 1.25 levels (about 5.6 times sparser than the median) removed
the shells of the open clouds and left the closed ones nearly whole.

How strongly the surface is pulled through the points (the screening weight) was measured on
the same kind of clouds: a clean cloud is best interpolated and a noisy one best smoothed, with
any normals (dipole-rs's, Open3D's or the true ones). Weight 16 for clean clouds, 1-1.5 for
noisy ones (`default_point_weight`: inverse to the variance of the noise measured in point
spacings, `noise_in_spacings`, clipped to [1, 16] then) instead of PoissonRecon's default of 4
lowered the mean Chamfer distance with the true normals by 14% on clean clouds, 11% at 0.3%
noise and 16% at 0.6% (8 meshes; at 0.1% and 0.18% noise the best weights lay between, 4-8
and about 2). Raising the clean clouds' weight further, to 64 (the clip now), lowered it by
another 6% with the true normals and 7% with dipole-rs's refitted ones (8 clean clouds; 128
gained 1-3% more on four of them and lost 1-3% on bumpy-cube, face and lilium). True normals gain more
from less screening than estimated ones, so the ratio of the two grows on noisy clouds even
as both distances fall (``bench/reconstruct.py`` reports weight 4 beside the default).

Normals estimated for orientation (`refit_normals`) are fitted again for the surface, each
point's jet over only those neighbours whose given normal lies within 32 degrees of its own
(``REFIT_AGREEMENT``): a neighbourhood then stops at a sharp edge and at the far side of a thin
part instead of rounding both, and it can reach further on a noisy cloud (2.5 times the
orientation's k, ``NOISY_REFIT_SCALE``). On the benchmark's clouds (``bench/reconstruct.py``)
this lowered the Chamfer distance of noisy clouds by about 8% on average against plain jets
over 1.5 times the neighbours (the previous refit; fandisk at 0.6% noise by 20%, smooth shapes
by 0-8%; 2 times the k instead of 2.5: about 1% less gain; 3 times: none more; agreement
within 45 or 60 degrees instead of 32: 1-6% less). A clean cloud's jets are cubic
(``CLEAN_REFIT_DEGREE``) over 1.25 times the k (``CLEAN_REFIT_SCALE``): against quadratic jets
over 0.75 times (the previous refit) the mean ratio of the Chamfer distance to the true
normals' on the 8 clean clouds fell from 1.088 to 1.062, lower on every mesh (bumpy-cube 1.036
-> 1.002, fandisk 1.112 -> 1.074, homer 1.092 -> 1.065); cubics over 1 or 1.5 times the k were
within 0.3% of that, quartics over 1.5 or 2 times 1% worse, quadratics over 0.55 times no
better; where fewer than 15 neighbours agree (near edges) the fit stays quadratic. On noisy
clouds cubics over 4-6 times the k were 1-3% worse than the quadratics. Plain jets over larger
neighbourhoods smooth smooth shapes but round sharp edges and thin parts; iid angular noise, by contrast, hardly matters to Poisson (true
normals with 10 degrees of random error: +0.5%): what costs is error correlated over a
neighbourhood, the rounding at features above all (the true normals averaged over the
orientation's k neighbours were as far from the truth as the estimated ones on fandisk).

A noisy cloud's points are moved onto a smooth surface before Poisson (`denoise_points`, the
``denoise`` option), whatever the normals (given, refitted or oriented here: the same for true
normals as for estimated ones): each point onto its quadratic jet over those of its `refit_k`
neighbours whose normal, the one Poisson gets, is within 32 degrees of its own (the refit's
jets, so the projection stops at sharp edges and at the far side of thin parts), and the
screening weight is then picked from the noise left in the moved points (a 10-neighbour plane
fit sees little of it: 20-64 instead of 1-1.5). Poisson is given samples that agree with the
jets the normals came from and interpolates them instead of smoothing the raw ones. On the 16
noisy clouds of ``bench/reconstruct.py`` (8 meshes, 15k points) it lowered the Chamfer distance
with dipole-rs's refitted normals by 10.4% at 0.3% noise (lower on all 8 meshes; fandisk and
face 18-19%) and 3.8% at 0.6% (homer, spot and cheburashka 2%, 7% and 10% higher, fandisk, face
and lilium 16-21% lower), with the true normals by 7.2% and 3.6%: the ratio of the two fell from 1.166 to
1.120 and from 1.183 to 1.171 (Open3D's normals gain too: on homer at 0.6% noise they now come
out 0.1% better than dipole-rs's). On clean clouds it was worse for every kind of normals (+9% with
dipole-rs's, +8% with the true ones; the points are already on the surface, and the jets round
detail), so a clean cloud is left as it is. Measured and left out: the moved points with the
weight of the raw cloud (1-1.5: 5.3% and 4.6% lower with dipole-rs's normals, 8.2% and 6.9%
with the true ones, a ratio of 1.198 and 1.206); jets over half the neighbours (5.2% and 0.5%
lower with dipole-rs's normals, the true normals' 0.4% and 2.4% higher: the ratio falls to
1.099 and 1.145 only because the true normals do worse); an MLS projection over every neighbour
(thin parts collapse: twice the distance for every kind of normals); for refitted normals, the
points moved onto the refit's own jets (whose neighbours agree by the normals as given, not the
refitted ones: 1.8% and 1.1% higher). The true normals gain from
the moved points about as much as estimated ones do, so they are moved whatever the normals' origin.

The fits of `denoise_points` no longer cut their neighbours at 32 degrees: each neighbour on
the point's side is weighted by ``exp(-(angle / 25 degrees)^2)`` for the angle between the two
normals (``DENOISE_ANGLE_SCALE``). Measured on the 16 noisy clouds with dipole-rs's refitted
normals, every sign set from the truth (so that orientation errors do not blur it): the hard
cut left the points much farther from the truth than the same cut by the true normals did
(Poisson with dipole-rs's normals on the points moved by the true normals' cut: 1.064 times
the true normals' distance on homer and spot at 0.6% noise, against 1.232 on their own), and
the excess lay mostly at strongly curved parts (legs, ears; the 5% of points farthest off held
all of it). The cause is the selection: normals estimated from the points tilt with the
points' own noise, and a neighbour joins a fit when its normal tilts as the point's does, so
the fit keeps the bump it should remove. The true normals with 15 degrees of random error as
the cut's normals did nearly as well as the exact ones (1.068), and so did dipole-rs's with random
error added (1.149), which pointed to a soft selection. Gaussian weights by the angle (scale
20, 25, 30, 35 degrees) lowered the mean Chamfer distance with dipole-rs's normals by 3.8%,
4.1%, 3.7% and 2.4% (spot at 0.6% noise by 9%, homer by 6%; fandisk, with its sharp edges,
within 0.6%), with the true normals by 3.5% and 2.4% at 20 and 25 degrees (less from 30
on); 25 is the best for estimated normals. The ratio of the two distances fell from 1.129 to
1.110. Left out: the same weights in the refit of the normals themselves (within 0.2% on
homer, spot, fandisk and cow at 0.6% noise, and 2-4% worse on the clean clouds, which are not
denoised). On homer and spot at 0.6% noise: a mean-shift of the point's own normal towards
its neighbours' before the cut (no gain); a cut by normals fitted over 2 or 4 times the
neighbours, or by normals fitted again over the moved points (1-2% worse); leaving in place
the points whose fit kept under 30-50% of the neighbours (within 0.5%). On bumpy-cube, cow and
fandisk: the screening weight halved or doubled after the new denoising (within 1%). On the 16
noisy clouds: cubic jets for the projection (0.4% lower on average, but 2-3% higher on fandisk
and lilium; the ratio 1.110 -> 1.108). On homer, spot, cow, fandisk and cheburashka at both
noise levels (10 clouds), against the adopted defaults: the projection over 3.5 or 5 times
the k (0.2% and 4% worse); the normals fitted again over the moved points, over 1 or 2.5
times the k (within 0.3%); Poisson given PCA normals over the k or 2.5 times the k (4% and
10% worse: fandisk 11-28%; PCA over the k is 2% better on homer at 0.6% noise, which is why
Open3D's normals beat dipole-rs's there), the orientation's own jets over the k (4% worse;
homer 2% better), their mean with the refitted ones (0.6% worse), the refit with the
projection's angle weights (Gaussian of 25 or 35 degrees, alone or within the 32-degree cut;
all within 1.3%); for the refit's signs, a vote of the 10 or 20 nearest neighbours where the
refitted direction turned more than 60 or 45 degrees from the given one (as many wrong signs
as before: they come in patches). On homer, spot and fandisk at 0.6% noise: the projection's
weights taken from the normals of a first Poisson surface (depth 7 or 8) instead of the refitted
ones (within 0.1%), or from the larger of the normals' angle and the turn of the normal that
the point's first jet predicts at the neighbour, fitted again (within 0.1%; the predicted turn
alone: 15% worse). What still separates the moved points from those the true normals move
(Poisson with dipole-rs's normals on the true normals' points: 1.056 times the true normals'
distance on these three, against 1.180 on their own) is not found by any of these.
On homer, spot, cow, fandisk and cheburashka at both noise levels (10 clouds, every sign set
from the truth), measured and left out: a Gaussian weight by distance in the projection,
``exp(-d^2 / (h r)^2)`` for the distance d and the farthest neighbour's r, over 2.5 or 4 times
the k (h = 0.35-0.7 over 2.5 times: 2-13% worse; h = 0.7 over 4 times: 1.9% better with
dipole-rs's normals, but 2.6% with the true ones and with Open3D's (homer at 0.6% noise 1.430
against dipole-rs's 1.472; spot 1.179 against 1.195), so both targets of the bench move away;
h = 0.6-1.0 over 4-6 times: within 0.5% of that); the projection's weights taken from PCA
normals over the k (2.3% worse; homer at 0.6% noise 1.5% better, fandisk 6% worse), from those
where they lie within 20 or 30 degrees of the refitted ones (1.1% and 1.5% worse), from the
mean of the two (0.7% worse) or from quadratic jets over the k (1.3% worse); the normals for
Poisson from a weighted plane fit (PCA within the 32-degree cut) over 1, 1.5 or 2.5 times the
k (within 0.3%; homer at 0.6% noise 1.9% better with the fit over the k, spot and
cheburashka 1-2% worse).
Remeasured with the angle-weighted projection (its neighbours kept at 2.5 times the k), on the
16 noisy clouds with the orientation's own signs: the refit over 2, 3 or 3.5 times the k
(0.3% worse, 0.1% better, within 0.05%) and its agreement within 26 or 37 degrees instead of 32
(cos 0.9: 0.7% worse; cos 0.8: within 0.05%, homer at 0.6% noise 1.7% better, cheburashka at
0.3% 1.7% worse); none adopted: such changes are below what 16 clouds tell apart from fitting
them.
The orientation's last sign tests (`refine.winding_islands`, then `refine.winding_slope`)
run again on the refitted normals, whose directions at the rims of thin parts differ from the
orientation's: 2% fewer points facing inward over the 24 clouds, the Chamfer distance within
0.2% (8 noisy clouds of cow, homer, cheburashka and fandisk).

What the true normals of ``bench/reconstruct.py`` hold that no fit to the points can: they are
the meshes' face normals, and the meshes are coarse (5.8k-12k faces for 15k points; adjacent
faces 5-11 degrees apart on spot, cow and homer). With the meshes' smooth normals instead (their
vertex normals interpolated over each face at the sample) the clean clouds' reconstructions
were 0-10% worse than with the face normals (spot 0.153 against 0.141, cow 0.308 against
0.279), and dipole-rs's refitted normals with every sign fixed came out at 0.990 times the
smooth normals' distance on average (1.044 times the face normals'): on a clean cloud what
remains of the ratio to the true normals is the facets. The bench reports that column, (b~).

Measured and left out for the noisy clouds' normals, on 8 of them (homer, cow, cheburashka and
fandisk at 0.3% and 0.6% noise), against the refit alone: a bilateral filter of the refitted
normals (a Gaussian over the neighbour distance times one over the angle, 20 neighbours, two
passes: 2.8% and 0.5% worse); a second refit over the points moved onto the first jets (within
0.4%); more samples per node (3 instead of 1.5: 7% worse at 0.3% noise and 1% better at 0.6%,
the true normals 13% and 3% worse); the screening weight of the refitted normals' reconstruction
alone scaled by 0.6, 1.5 or 2.5 (worse). What estimated normals cost on such clouds is mostly the
noise of the positions they are fitted to: refitted over the noise-free samples (the same
neighbours, every sign set from the truth, the points as sampled) the ratio to the true normals
fell to 1.10-1.16 on homer, cow and cheburashka, where it is 1.17-1.29 from the noisy ones.

Measured and left out: weighting the samples by the orientation's confidence (PoissonRecon's
``--confidence``) or dropping the least confident ones (both made the surfaces worse: the
points whose sign is uncertain lie on thin parts, where the surface needs them); more samples
per node (smoother, but worse for every kind of normals); averaging the oriented normals over
their neighbours before Poisson (within 1%). For the refit (noisy clouds unless said): jets of
degree 3 or 4 over 2-3 times the neighbours (worse directions than degree 2); a bilateral
filter of the normals (as good at sharp edges, worse on smooth shapes); a second pass with the
refitted normals as the reference (within 1%, worse on smooth shapes); choosing per point
between the agreeing fits over 1 and 2.5 times the neighbours by their residuals (within 1%);
normals taken from a first Poisson surface, iterated (worse: the surface is smoother still);
screening weights below 1 (better with the true normals, worse with estimated ones); flipping
points whose neighbours in their tangent plane mostly face the other way (the wrong signs
come in patches: a tenth of them fixed, with some right ones flipped). Depth 9 instead of 8 on
the clean 15k-point clouds lowered the Chamfer distance with the true normals and with
dipole-rs's alike (not adopted yet: the depth follows the point count only; remeasured with
the cubic refit: dipole-rs's fell by 0-19%, 6.6% on average, the true normals' by 1-19%, 7.4%,
so their ratio rose from 1.062 to 1.072); depth 7 or 9 instead of 8 on the noisy clouds: within
2% either way.

Which clouds get the noisy settings (the quadratic refit over 2.5 times the k, the denoising)
was first decided by `dipole_rs.auto_k` alone (above its clean value), which grows only from
about 0.27 spacings of noise: clouds at 0.1-0.25% noise of the diagonal (0.11-0.27 spacings)
were treated as clean. Measured on 7 meshes (homer, cow, teapot, spot, fandisk, 3holes at
0.05-0.25% noise with the tenfold density change, 15k points), the noisy settings against the
clean ones: from 0.15 spacings on better on every cloud with dipole-rs's normals (0.68-0.99
times the distance; 3holes at 0.25% noise 0.706, teapot at 0.15% 0.682, cow at 0.154 spacings
0.992) and with the true ones (0.75-1.00); below that better on all but cow (0.067-0.137
spacings: 0.71-0.96, cow at 0.097 and 0.126 spacings 1.22 and 1.09 times, its ears and legs
rounded). So a cloud measuring 0.15 spacings or more (`NOISY_NOISE`) is noisy too; the clouds
of ``bench/reconstruct.py`` measure under 0.05 or over 0.27 and keep their settings. On 3holes
at 0.3% noise (0.268 spacings, auto_k 20) the distance with dipole-rs's normals fell from
0.966 to 0.678. On the bench's meshes at 0.15% noise (``bench/reconstruct.py --conditions
noisy-0.15``, 0.18-0.22 spacings, auto_k 20 on all 8): dipole-rs's mean distance 0.684 ->
0.523, the true normals' 0.562 -> 0.469, the ratio of the two 1.217 -> 1.105; better than
Open3D's pipeline (whose normals get the same denoising) on 7 of 8 clouds instead of 4.

Measured for the noisy clouds' refit and left out, each on 12 noisy clouds (6 meshes, 0.3% and
0.6% noise) against the ratio of 1.196 of the adopted refit: Gaussian weights over 4 times the
k (1.198); Tukey reweighting by the jet's residuals, two passes (1.207); 3.5 or 5 times the k
(1.191, 1.194); agreement within 26 degrees over 5 times (1.199); one radius for the whole
cloud (the 80% quantile of the 2.5k-th neighbour distance, so that the dense parts of a cloud
of uneven density fit up to 3 times as many points) (1.190); the 2.5k neighbours nearest in
the tangent plane of the point's normal out of 3.75 times the k nearest (so that a point's
offset along the normal does not pick neighbours offset the same way) (1.201). None moves the
ratio by more than 1%: what normals estimated from the points cost on a noisy cloud is mostly
the points' own noise at scales above the fit's radius, which such normals follow and the true
normals do not (Poisson then reproduces it, as the positions agree with it); the excess
distance is spread over the whole surface (its median as much as its 99th percentile), not
concentrated at edges.

A quadratic refit whose curvature terms do not fit its neighbours significantly better than
a plane (an F test of the three terms at the 5% level, ``REFIT_PLANE_F`` = 2.6) gives the
plane's normal (`refit_directions`' ``plane_test``): where the neighbourhood is one-sided (a
rim, a density change) the quadratic's slope at the point bends to the noise. On the 30 noisy
clouds of ``bench/reconstruct.py``'s default set and of its other 7 meshes (the test also in the
cubic refit's quadratic fallbacks then), with the
orientation's signs: the Chamfer distance 0.23% lower on average (fandisk at 0.3% and 0.6%
noise 0.9% and 1.7%, screwdriver at 0.6% 1.1%, alligator, a flat sheet, at 0.6% 5.7% lower,
at 0.3% 1.5% higher; 1 cloud more than 1% worse, 3 more than 1% better). Levels of 1.5 and 8
instead of 2.6: 0.03% lower and 0.01% higher on average. The same test for the denoising's
projection (onto the plane where its curvature is not significant): 9% worse (the plane's
height at a point is its neighbours' mean, which flattens every curve). The clean clouds' cubic
refits do not take the test: their quadratic fallbacks (10-14 agreeing neighbours, at edges)
are too few for its level, and with it the 8 clean clouds' mean ratio to the true normals
rose from 1.0573 to 1.0580 (cow 0.7% worse, fandisk 0.4% better).

On the noisiest clouds Poisson gets normals refitted over a wider cut, 46 degrees
(``WIDE_REFIT_AGREEMENT`` = 0.7) instead of 32, where `noise_in_spacings` measures at least
0.38 (``WIDE_REFIT_NOISE``), while the denoising still weighs its neighbours by the 32-degree
refit. With such noise the given normals (the orientation's jets over the k) turn further, and
the 32-degree cut keeps the neighbours whose normals turn as the point's does (see below: where
it keeps few, the refit inherits the point's error). Measured on the 30 noisy clouds of both
mesh sets with the orientation's signs, the refit for Poisson alone changed: at 0.6% noise (0.39-0.45
spacings) within 46 degrees lower on all 15 clouds (mean 0.990 of the distance; screwdriver
0.972, alligator 0.961, homer 0.992), within 60 degrees on 14 (0.988; cow 0.2% higher); at 0.3%
noise (0.27-0.43 spacings) 0.1% and 0.4% higher on average, lower on 6 of 15 (the two that measure
0.38 or more, arm and alligator, 1.3% and 0.3% lower). The same wider cut also for the
denoising's weights was 4-6% worse on fandisk (its weights then cross the sharp edges). With
the wider cut, the denoising's angle scale at 0.6% noise (15 clouds): 20, 30 or 35 degrees
instead of 25 were 0.8%, 0.4% and 1.5% worse on average (lower on 5, 6 and 2 of the 15).

Where Open3D's pipeline still wins (homer at 0.6% noise: 1.022 times its distance), the loss
splits into signs, directions and points (``bench/reconstruct_split.py``). With every sign set
from the truth, Poisson with each kind of normals (dipole-rs's refit, Open3D's PCA over the k,
the true normals) on the points that each kind's denoising gives: on dipole-rs's points 1.465,
1.434, 1.353; on Open3D's 1.444, 1.437, 1.346; on the true normals' 1.296, 1.291, 1.202. Over
the 16 noisy clouds, against dipole-rs's normals on its own points: Open3D's normals there
1.005 (better on 5: bumpy-cube, cow, homer and spot at 0.6% noise, cow at 0.3%), the true
normals 0.947; dipole-rs's normals on the true normals' points 0.950, on Open3D's 1.018; the
true normals on their own points 0.904. The points and the directions each hold about half of
what separates dipole-rs from the true normals. (With the wider cut above, adopted after this:
dipole-rs's normals on its points 1.452 on homer, 1.438 on Open3D's, 1.287 on the true
normals'; over the 16 clouds Open3D's normals on dipole-rs's points 1.008, better on 3: cow at
both levels, homer at 0.6%; on the other 7 meshes' 14 noisy clouds 1.005, better on 3, from 6.)
On homer PCA directions beat the refit's on every set of points, and dipole-rs's 0.8% wrong
signs cost 1.7% (Open3D's 1.0% cost it 1.5%; with the wider cut, 1.9%, and with every sign
true dipole-rs's 1.452 would beat Open3D's pipeline, 1.458). At 0.6% noise the PCA normals on dipole-rs's points were also better on spot and cow (1.3% and
2.7%), worse on fandisk and cheburashka (0.8% and 1.7%), although the refit's angle to the true normals is the smaller at nearly every point
(homer: 8.8 against 10.2 degrees at the median). The exception is the 3% of points where the
two disagree by more than 30 degrees: there PCA is nearer the truth (homer 38.5 against 44.3
degrees, spot 26.8 against 43.3) and the refit had few agreeing neighbours (median 29 of 120
against 96), its point's given normal being 26-38 degrees off: the cut keeps the neighbours
tilted as that normal is. Measured and left out, on homer, spot, cow, fandisk and cheburashka
at 0.3% and 0.6% noise (10 clouds, the orientation's signs, mean ratio to the adopted refit):
PCA over the k without a cut for Poisson, the refit's points kept (1.0069; 0.6% noise on
homer, spot and cow 1.8%, 1.2% and 2.4% better, cheburashka 2% worse at both levels, fandisk 5% at 0.3%),
within the 32-degree cut (1.0041), over 1.5 times the k (1.0091), over the moved points
(1.0055); quadratic jets over the k (1.0050); the PCA normal where it lies more than 30
degrees from the refitted one (0.9980, homer 0.8% better; also for the denoising: 1.0065),
more than 20 (1.0186 with the denoising), or within 15 (1.0035); an agreement of 46 or 60
degrees at both noise levels (cos 0.7: 0.9995, lower at 0.6% noise and higher at 0.3% on all 10;
cos 0.5: 1.0019; hence the wider cut above, at 0.38 spacings of noise or more; also for the
denoising: 1.0077 and 1.0397, homer and spot at 0.6% noise 2.2-3% better, fandisk 4-17% worse); the cut centred on the mean of the agreeing
neighbours' normals instead of the point's own, once or three times (8 of the clouds; worse on
the smooth shapes: homer 0.6-4%); per point the widest of the fits over 1, 1.6 and 2.5 times the k whose
normal lies within 1.5-2.5 standard errors of every narrower one (Lepski's rule; within 1.2%
on every cloud, homer 0-0.8% better); the signs flipped where they disagree with the normal of
the first surface's nearest vertex, reconstructed again up to three times (homer 120 -> 143
wrong signs, cow 496 -> 491; within 0.4%). With the wider cut, on homer, cow and cheburashka at
0.6% noise and homer at 0.3%: the points the denoising leaves where they are (their weights sum
to under 10: 244-631 points, 14-20% of them wrong at 0.6% noise, though a third of homer's and a
quarter of cow's wrong signs) left out of Poisson or flipped: 3.4-5.1% and 0.2-6.3% worse.
Where homer's 120 wrong signs at 0.6% noise come from: the noise along the true normal is 1.09
nearest-neighbour spacings (sd), so on its parts under 4 spacings thick (265 points; thickness
along the true normal from each point's nearest mesh point) a point strays halfway to the other
face often, and 57 of them (21%) are wrong; the other 63 lie on thicker parts (median 5.3
spacings). They are set in propagation (122 wrong after it; the later stages fix 2, and
`winding_gradient`, which `reconstruct` does not use, 12 more), and no option of `orient` moves
them much (diffusion passes 0-2, softening 0.5-2, network off: 102-121). The noisy side rule
finds no two-sheet neighbourhoods there (its evidence on homer is as often wrong as right), and
the least confident points (under 0.6-0.7: 240-657 points) hold 63-90 of the wrong ones mixed
with right ones (components of them 25-50% wrong), so no test by region separates them.

Where the signs still cost on the clean clouds (seed 0): cow's tail lies on its rump and passes
into it (the mesh intersects itself: 100 of its 15k samples lie inside the solid, 53 of its
162 wrong signs among them; at the crossing the tail's points sit in the rump's sheet with
normals within 23 degrees of the rump's, so no cut of a graph by normals parts them), and
cheburashka's wrong signs lie mostly along the 2-spacing gap between its legs (setting the 24
there right closes 0.004 of the 0.006 its signs cost). The islands' tangent-plane cut
(`refine.ISLAND_TANGENT`) turned 83 of cow's 857 wrong signs over 5 draws right. Measured and
left out (2026-12-25): dropping from Poisson the points inside the cloud's own solid (its
winding number above 0.75 both 1.5 spacings ahead and behind: cheburashka clean 0.175 ->
0.183, cow's tail not found); 3 samples per node at 0.6% noise (dipole-rs's distance higher on
12 of 16 draws). For the denoising (homer at 0.6% noise, every sign true, the mean distance of
the moved points to the truth in thousandths of the diagonal): 1.50 with the refit's weights,
1.27 with the true normals', 1.24 with the smooth true normals', 1.38 with the true normals
carrying the refit's errors shuffled among the points and 1.35 with another draw's errors (as
large and as smooth, but independent of these points' noise): what costs is that the refit's
errors follow the points' own noise. Weights from the other half's normals, each half of the
points fitted apart (1.53: half the points a fit), or from normals averaged over their 16
nearest same-side neighbours (1.41, but Poisson's distance 0.3% higher over the 16 noisy-0.6
draws of seeds 0-1, fandisk 3%; within 32 degrees: no gain) were left out.
Fewer samples per node on the clean clouds (seed 0; 1.0, the low end PoissonRecon documents
for noise-free samples, instead of 1.5): dipole-rs's mean distance on the 8 clean clouds 0.171
-> 0.150 and the true normals' 0.160 -> 0.133 (lilium 0.151 -> 0.103, homer 0.165 -> 0.129),
their ratio 1.057 -> 1.100; 1.25 gave 0.160 and 0.148 (ratio 1.067). Left out: the same 8
meshes sampled without noise but with the noisy conditions' tenfold density change came out
worse at 1.0 (dipole-rs's mean 0.259 -> 0.313; bumpy-cube 0.090 -> 0.284, spot 0.251 -> 0.466:
the octree refines below the sparse parts' spacing and opens holes there), so a lower setting
needs a choice by local density. Also within noise (all 24 clouds, seed 0): 16 or 32
Gauss-Seidel iterations instead of 8 (mean ratio 1.0977 -> 1.0983, 1.0980; the distances
within 0.05%), a full octree to depth 6 instead of 5 (noisy clouds: dipole-rs's distance 0.2%
lower, the ratio 1.1179 -> 1.1187).

One draw of a cloud is not the cloud (``bench/reconstruct_seeds.py``: base seeds 0-4, seed 0
being ``bench/reconstruct.py``'s draw). With up to 3 diffusion passes (`dipole_rs.orient`'s
default since 2026-12-25; one before): homer at 0.6% noise came out at 1.013, 0.932, 0.909,
0.957 and 0.965 times Open3D's pipeline's distance, homer at 0.3% at 0.827, 0.894, 1.003, 0.993
and 0.946, spot at 0.6% at 0.986, 0.988, 0.978, 1.001 and 1.002: dipole-rs beat it on 75 of the
80 noisy draws and on all 16 noisy clouds by the mean of their five. The mean ratio to the true
normals' distance is 1.0969 on seed 0 and 1.0987 on the means (one pass: 1.0975 and 1.1002;
cow, clean, 1.135 on the means: 1% of its signs wrong, most on parts under 3 spacings thick,
its tail lying on its rump).
"""

from __future__ import annotations

import math

import numpy as np

from ._interop import as_points_and_normals
from ._validate import as_rows, non_negative_float, positive_int, unit_rows

__all__ = ["reconstruct", "poisson_inputs", "separate_pieces", "default_depth", "default_point_weight",
           "noise_in_spacings", "refit_k", "refit_degree", "refit_directions", "denoise_points"]

#: Octree depths accepted by `reconstruct` (PoissonRecon's memory grows about 4x a level).
MIN_DEPTH, MAX_DEPTH = 2, 14

#: `reconstruct`'s density trim: octree levels below the median vertex density (see the notes).
DEFAULT_TRIM = 1.25
#: What the error of a surface the trim removes whole advises (the CLI says it in its own terms).
TRIM_ADVICE = "lower trim or pass trim=0"
#: Screening weights `default_point_weight` picks for a clean cloud and for a noisy one.
CLEAN_POINT_WEIGHT, NOISY_POINT_WEIGHT = 64.0, 1.0
#: The noise, in point spacings, at which `default_point_weight` reaches its low weight: it is
#: ``(UNIT_WEIGHT_NOISE / noise)^2`` in between (inverse to the noise variance).
UNIT_WEIGHT_NOISE = 0.37
#: Neighbours of the refit of estimated normals, as multiples of `dipole_rs.auto_k`: a noisy
#: cloud's fits reach further (the noise averages out), a clean cloud's cubic fits a little
#: further than its k (a cubic has 10 coefficients against the quadratic's 6).
NOISY_REFIT_SCALE, CLEAN_REFIT_SCALE = 2.5, 1.25
#: Jet degrees of the refit: quadratic on a noisy cloud (higher degrees fit the noise), cubic
#: on a clean one (less bias where the curvature changes).
NOISY_REFIT_DEGREE, CLEAN_REFIT_DEGREE = 2, 3
#: `refit_directions`' F test of a quadratic fit's curvature terms against the plane's: below
#: this (the 5% level of F(3, m) for large m) the plane's normal is taken. See the module notes.
REFIT_PLANE_F = 2.6
#: Jet degrees `refit_directions` fits.
REFIT_DEGREES = (2, 3)
#: A neighbour joins a point's refit only when their given normals agree this well (cosine;
#: 0.85 is 32 degrees): fits stop at sharp edges and at the far side of thin parts.
REFIT_AGREEMENT = 0.85
#: On a cloud whose `noise_in_spacings` measures at least ``WIDE_REFIT_NOISE`` (0.6% noise of
#: the diagonal measures 0.39-0.45 on the bench's 15k-point clouds, 0.3% 0.27-0.43), the
#: normals Poisson gets are refitted over the neighbours within ``WIDE_REFIT_AGREEMENT`` (0.7
#: is 46 degrees) instead: the given normals turn further with such noise, and the 32-degree
#: cut keeps the neighbours that turn as the point's does. The denoising still weighs its
#: neighbours by the 32-degree refit (see the module notes).
WIDE_REFIT_NOISE, WIDE_REFIT_AGREEMENT = 0.38, 0.7
#: `denoise_points`' weighting of its neighbours by how far their normals turn from the point's:
#: ``exp(-(angle / 25 degrees)^2)`` (0.85 at 10 degrees, 0.24 at 30, 0.04 at 45), and none
#: from the far side (an angle over 90 degrees: the other side of a thin part). See the module
#: notes for what a hard cut at 32 degrees, which this replaced, cost.
DENOISE_ANGLE_SCALE, DENOISE_AGREEMENT = 25.0, 0.0
#: Fewest neighbours of a refit (`refit_k` gives at least this many); the core's fits keep the
#: given direction where fewer agree (``rust/refit.rs``: 15 for a cubic).
_REFIT_MIN_NEIGHBOURS = 10
#: A cloud whose `noise_in_spacings` measures at least this is noisy for the refit and the
#: denoising even where `dipole_rs.auto_k` stays at its clean value (it grows from about 0.27
#: spacings on). Clean clouds measure 0.002-0.05; see the module notes for what the noisy
#: settings gained from 0.15 on (and cost below it on cow).
NOISY_NOISE = 0.15
#: Neighbours of the noise estimate, and at most this many points sampled for it (as in the
#: core's `auto_k`, so both see the same noise).
_NOISE_K, _NOISE_SAMPLE = 10, 20_000

_INSTALL_HINT = 'pip install "dipole-rs[mesh]"'


def _pymeshlab():
    try:
        import pymeshlab
    except ImportError as exc:
        raise ImportError(
            f"dipole_rs.reconstruct needs PyMeshLab for screened Poisson reconstruction: {_INSTALL_HINT} "
            f"({exc})"
        ) from exc
    return pymeshlab


def default_depth(n_points):
    """Octree depth `reconstruct` uses for a cloud of ``n_points`` points.

    ``clip(round(log4(n)) + 1, 6, 10)``: a surface sampled by n points has about n / 4^d
    points a leaf at depth d when the octree is fitted to it, so ``log4(n)`` gives about one
    point a leaf and one more level resolves detail finer than the spacing (Poisson's
    screening keeps it from overfitting noise). 10k-20k points -> 8, 100k -> 9, 1M -> 10.

    Parameters
    ----------
    n_points : int

    Returns
    -------
    int
    """
    n_points = max(int(n_points), 1)
    return int(np.clip(round(math.log(n_points, 4)) + 1, 6, 10))


def default_point_weight(points):
    """Screening weight `reconstruct` uses for a cloud: high when it is clean, low when noisy.

    ``clip((0.37 / noise)^2, 1, 64)``, inverse to the variance of the cloud's noise (measured
    as `noise_in_spacings` does): 64 up to 0.046 spacings of noise, 16 at 0.09 (clean scans
    measure about 0.02-0.09), 1 from 0.37 on. On the benchmark's clouds (15k points) a clean
    one measures 0.002-0.05 spacings (weight 55-64), 0.3% noise of the diagonal 0.30-0.34
    (1.2-1.5) and 0.6% noise 0.40-0.42 (1); see the module notes for what each weight gained.

    Parameters
    ----------
    points : (n, 3) array_like of float

    Returns
    -------
    float
    """
    return _point_weight_for_noise(noise_in_spacings(points))


def _point_weight_for_noise(noise):
    if not noise > 0:
        return CLEAN_POINT_WEIGHT
    return float(np.clip((UNIT_WEIGHT_NOISE / noise) ** 2, NOISY_POINT_WEIGHT, CLEAN_POINT_WEIGHT))


def noise_in_spacings(points):
    """How far the points scatter off their surface, in point spacings (scale-free).

    The median, over at most 20 000 points spread through the cloud, of the RMS distance of
    each point's 10 nearest neighbours (itself included) from their best-fit plane, divided by
    the spacing their radius r implies, ``r / sqrt(10 / pi)``; the same measure
    `dipole_rs.auto_k` grows k with. Curvature adds a little (a sphere of 3000 points: 0.02).

    Parameters
    ----------
    points : (n, 3) array_like of float

    Returns
    -------
    float
        0 for fewer than 10 points or points that all coincide.
    """
    from . import _core

    points = as_rows(points, "points")
    n = len(points)
    if n < _NOISE_K or not np.ptp(points, axis=0).max() > 0:  # too few, or all coincide
        return 0.0
    # In the cloud's unit frame (the measure is scale-free): at 1e200 the squared distances
    # would overflow, at 1e-200 vanish.
    centre, scale = _unit_frame(points)
    points = (points - centre) / scale
    stride = max(-(-n // _NOISE_SAMPLE), 1)
    neighbours = points[_core.knn(points, _NOISE_K)[::stride]]  # (m, 10, 3), each point first
    centred = neighbours - neighbours.mean(axis=1, keepdims=True)
    smallest = np.linalg.eigvalsh(np.einsum("mki,mkj->mij", centred, centred))[:, 0]
    radius = np.linalg.norm(neighbours[:, -1] - neighbours[:, 0], axis=1)
    spacing = radius / math.sqrt(_NOISE_K / math.pi)
    off_plane = np.sqrt(np.maximum(smallest, 0.0) / _NOISE_K)
    usable = spacing > 0  # duplicate points: no spacing to measure against
    if not usable.any():
        return 0.0
    return float(np.median(off_plane[usable] / spacing[usable]))


def refit_k(points):
    """Neighbours `reconstruct` refits estimated normals with.

    ``round(2.5 * k)`` on a noisy cloud and ``round(1.25 * k)`` on a clean one, for
    ``k = dipole_rs.auto_k(points)``, at least 10 and at most the point count. A cloud is
    noisy when k is above its clean value, ``clip(n // 100, 10, 20)`` (k grows with the
    noise), or when `noise_in_spacings` measures 0.15 or more (where k has not grown yet).
    Each fit uses only the neighbours whose given normal agrees with the point's (see
    `reconstruct`'s `refit_normals`), so the wider noisy neighbourhoods stop at sharp edges.

    Parameters
    ----------
    points : (n, 3) array_like of float

    Returns
    -------
    int
    """
    return _refit_settings(as_rows(points, "points"))[0]


def refit_degree(points):
    """Jet degree `reconstruct` refits estimated normals with: 2 on a noisy cloud, 3 on a clean one.

    The cloud is noisy as `refit_k` judges it (`dipole_rs.auto_k` above its clean value, or
    `noise_in_spacings` at least 0.15). On a
    noisy cloud a cubic fits the noise (worse directions over 2.5-6 times the neighbours than
    the quadratic); on a clean one it follows changing curvature that the quadratic rounds.

    Parameters
    ----------
    points : (n, 3) array_like of float

    Returns
    -------
    int
    """
    return _refit_settings(as_rows(points, "points"))[1]


def _refit_settings(points):
    """``(k, degree, noisy, noise)`` for validated ``(n, 3)`` points: `refit_k`, `refit_degree`,
    whether the cloud is noisy (`dipole_rs.auto_k` above its clean value, or
    `noise_in_spacings` at least `NOISY_NOISE`), and the `noise_in_spacings` measured for that
    (None where k alone decided)."""
    from .pipeline import auto_k

    k = auto_k(points)
    clean_k = int(np.clip(len(points) // 100, 10, 20))
    noise = None if k > clean_k else noise_in_spacings(points)
    noisy = noise is None or noise >= NOISY_NOISE
    scale = NOISY_REFIT_SCALE if noisy else CLEAN_REFIT_SCALE
    degree = NOISY_REFIT_DEGREE if noisy else CLEAN_REFIT_DEGREE
    return int(min(max(round(scale * k), _REFIT_MIN_NEIGHBOURS), len(points))), degree, noisy, noise


def _surface_agreement(noisy, noise):
    """The agreement (cosine) of the refit that gives Poisson its normals, for a cloud's
    `_refit_settings` flag `noisy` and its `noise_in_spacings` (measured wherever `noisy`):
    `WIDE_REFIT_AGREEMENT` on a noisy cloud measuring at least `WIDE_REFIT_NOISE` spacings,
    `REFIT_AGREEMENT` otherwise."""
    return WIDE_REFIT_AGREEMENT if noisy and noise >= WIDE_REFIT_NOISE else REFIT_AGREEMENT


def refit_directions(points, normals, k, *, agreement=REFIT_AGREEMENT, degree=2, plane_test=REFIT_PLANE_F):
    """Normals fitted again, each over only the neighbours whose given normal agrees with its own.

    For every point, a jet (height function of degree ``degree`` over the PCA plane of the
    neighbourhood, centred on the point) is fitted to those of its ``k`` nearest neighbours
    (itself included) whose given normal has a cosine of at least ``agreement`` with its given
    normal; its normal at the point takes the side of the given one. A neighbourhood thus stops
    at a sharp edge (the other face's normals disagree) and at the far side of a thin part
    (opposite normals). Where fewer than 10 neighbours agree, or the fit is degenerate, the
    given normal is kept; a cubic fit with fewer than 15 agreeing neighbours is a quadratic one.
    With ``degree=2``, a fit whose curvature terms do not fit the neighbours significantly
    better than a plane (an F test of the three terms, ``plane_test``) gives the plane's normal
    instead: where a noisy neighbourhood is one-sided the quadratic's slope bends to the noise.

    The fits run in parallel in the core, each point's neighbours found as it is fitted, so
    memory stays at the size of the output on large clouds.

    Parameters
    ----------
    points : (n, 3) array_like of float
    normals : (n, 3) array_like of float
        Oriented normals (estimates: their directions are refitted, their signs kept); zero
        rows are an error.
    k : int
        Neighbours considered for each fit (3 to n).
    agreement : float, optional
        Least cosine between two given normals for one point to join the other's fit
        (0.85, the default, is 32 degrees; -1 uses every neighbour).
    degree : int, optional
        Jet degree, 2 (default: quadratic, for noisy clouds) or 3 (cubic, for clean ones; see
        `refit_degree`).
    plane_test : float or None, optional
        The F statistic of the quadratic terms, ``((RSS_plane - RSS_quadratic) / 3) /
        (RSS_quadratic / (m - 6))`` over the ``m`` agreeing neighbours, below which a quadratic
        fit gives the plane's normal (2.6, the default, is the 5% level for large m); None
        always keeps the quadratic. Degree 3 ignores it (its quadratic fallback has too few
        neighbours for that level).

    Returns
    -------
    (n, 3) float64
        Unit normals.
    """
    points, normals = as_points_and_normals(points, normals)
    if normals is None:
        raise TypeError("refit_directions needs normals (their signs and agreement guide the fit)")
    k = positive_int(k, "k", minimum=3, maximum=max(len(points), 3))
    agreement = _cosine(agreement, "agreement")
    if isinstance(degree, (bool, np.bool_)) or not isinstance(degree, (int, np.integer)):
        raise TypeError(f"degree must be an integer, got {degree!r:.60}")
    if int(degree) not in REFIT_DEGREES:
        raise ValueError(f"degree must be one of {REFIT_DEGREES}, got {degree}")
    degree = int(degree)
    if plane_test is not None:
        plane_test = non_negative_float(plane_test, "plane_test")
    return _fit_jets(points, unit_rows(normals, len(points)), k, agreement, degree, feet=False, plane_test=plane_test)


def _fit_jets(points, normals, k, agreement, degree, feet, angle_scale=None, plane_test=None):
    """`refit_directions` (``feet`` False) or `denoise_points` (True) for validated ``(n, 3)``
    points and unit normals; ``angle_scale`` (degrees) weights the agreeing neighbours as
    `denoise_points` does (None: all alike); ``plane_test`` as in `refit_directions`. The fits
    run in the core, one point at a time (no neighbour table is held: memory stays at the
    output's size)."""
    from . import _core

    points = np.ascontiguousarray(points, dtype=np.float64)
    normals = np.ascontiguousarray(normals, dtype=np.float64)
    return _core.agreeing_jets(points, normals, int(k), agreement=float(agreement),
                               degree=int(degree), angle_scale=None if angle_scale is None else float(angle_scale),
                               feet=bool(feet), plane_test=plane_test)


def denoise_points(points, normals, k, *, agreement=DENOISE_AGREEMENT, angle_scale=DENOISE_ANGLE_SCALE):
    """The points moved onto a smooth surface: each onto its quadratic jet over its neighbours,
    weighted by how well their normals agree with its own (an MLS projection that stops at
    sharp edges and at the far side of thin parts).

    Each point's jet is fitted, as a height over the PCA plane of the neighbourhood, to those of
    its ``k`` nearest neighbours (itself included) whose normal has a cosine of at least
    ``agreement`` with its own (0, the default: the same side), each weighted by
    ``exp(-(angle / angle_scale)^2)`` for the angle between the two normals (25 degrees, the
    default: 0.85 at 10 degrees, 0.24 at 30, 0.04 at 45); the point moves along that plane's
    normal to the jet's height at it. Only the normals' directions matter (the agreement is
    signed). Where the weights sum to less than 10, or the fit is degenerate, the point stays
    where it is. `reconstruct` does this on noisy clouds (`denoise`), whatever the normals'
    origin.

    A hard cut at 32 degrees (``agreement=0.85, angle_scale=None``, this function's former
    default) selects neighbours by normals that carry the points' own noise when they are
    estimated from them, and keeps the noise it should remove: on the 16 noisy clouds of
    ``bench/reconstruct.py`` the weighting lowered the Chamfer distance with dipole-rs's
    (refitted, sign-corrected) normals by 4.1% on average (spot at 0.6% noise 9%), with the
    true normals by 2.4% (see the module notes).

    Parameters
    ----------
    points : (n, 3) array_like of float
    normals : (n, 3) array_like of float
        Oriented normals (they weight each fit's neighbours); zero rows are an error.
    k : int
        Neighbours considered for each fit (3 to n).
    agreement : float, optional
        Least cosine between two normals for one point to join the other's fit (0, the
        default, leaves out only the far side; 0.85 is 32 degrees; -1 uses every neighbour).
    angle_scale : float or None, optional
        Angle in degrees (> 0) over which a neighbour's weight falls by ``1/e``; None weighs
        every agreeing neighbour alike.

    Returns
    -------
    (n, 3) float64
    """
    points, normals = as_points_and_normals(points, normals)
    if normals is None:
        raise TypeError("denoise_points needs normals (their agreement chooses each fit's neighbours)")
    k = positive_int(k, "k", minimum=3, maximum=max(len(points), 3))
    agreement = _cosine(agreement, "agreement")
    if angle_scale is not None:
        angle_scale = non_negative_float(angle_scale, "angle_scale")
        if not angle_scale > 0:
            raise ValueError(f"angle_scale must be positive (degrees) or None, got {angle_scale}")
    return _fit_jets(points, unit_rows(normals, len(points)), k, agreement, 2, feet=True, angle_scale=angle_scale)


def _cosine(value, name):
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a number, got {value!r:.60}")
    value = float(value)
    if not -1.0 <= value <= 1.0:
        raise ValueError(f"{name} must be a cosine in [-1, 1], got {value}")
    return value


def reconstruct(
    points,
    normals=None,
    *,
    depth=None,
    trim=DEFAULT_TRIM,
    point_weight=None,
    samples_per_node=1.5,
    threads=None,
    orient_options=None,
    refit_normals=None,
    denoise=None,
):
    """A triangle mesh of the surface the cloud samples (screened Poisson, trimmed).

    Points far from the rest of the cloud (`dipole_rs.artefacts.far_apart`: junk records, stray
    returns) support no surface and are left out of it, as are exact copies of a point and its
    normal (`poisson_inputs` says which rows Poisson gets).

    Parameters
    ----------
    points : (n, 3) array_like of float, Open3D PointCloud, trimesh PointCloud or Trimesh
        The cloud (see `dipole_rs.orient` for what is accepted). An Open3D cloud's normals are
        used when it has them and `normals` is not given (they must then be oriented).
    normals : (n, 3) array_like of float, optional
        Oriented normals (outward). None orients the cloud first with `dipole_rs.orient`.
        Their lengths are ignored (they are normalised); zero-length normals are an error.
    depth : int, optional
        Octree depth, 2-14; each level halves the smallest feature resolved and roughly
        quadruples time and memory. None (default) picks it from the point count
        (`default_depth`: 8 for 10k-20k points, 10 at most).
    trim : float or None, optional
        Remove the unsupported shell: vertices whose Poisson density is more than `trim`
        octree levels below the median vertex density are dropped, with the faces that use
        them (1.25, the default, is about 5.6 times sparser than the median; see the module
        notes). 0 or None keeps the closed Poisson surface.
    point_weight : float, optional
        Screening weight (PoissonRecon's ``--pointWeight``, >= 0): how strongly the surface
        is pulled through the points rather than smoothed. None (default) picks it from the
        noise of the points Poisson gets (`default_point_weight`: 64 for a clean cloud down to
        1 for a noisy one; a denoised cloud, see `denoise`, gets 20-64); PoissonRecon's own
        default is 4.
    samples_per_node : float, optional
        Minimum samples per octree leaf (``--samplesPerNode``); raise it (5-20) for noisy
        clouds to smooth more.
    threads : int, optional
        Worker threads for PoissonRecon (OpenMP). None (default) uses one: its workers
        spin-wait, and on a machine whose CPUs are busy with other work two threads were
        measured ten times slower than one (73 s against 7.5 s for 15k points); pass more on
        a machine of your own.
    refit_normals : bool, optional
        Treat the normals as estimates and fit their directions again for the surface,
        keeping only their signs (`refit_directions`): each point's jet uses those of its
        `refit_k` nearest neighbours whose given normal is within 32 degrees of its own, so
        fits stop at sharp edges and at the far side of thin parts; quadratic jets over 2.5
        times `dipole_rs.auto_k` on a noisy cloud (the plane's normal where an F test finds
        their curvature terms not significant), cubic ones over 1.25 times on a clean one
        (`refit_degree`). On a cloud measuring at least 0.38 spacings of noise
        (`noise_in_spacings`; ``WIDE_REFIT_NOISE``) Poisson gets normals refitted over the
        neighbours within 46 degrees instead, while the denoising still weighs by the
        32-degree ones (about 1% lower distances at 0.6% noise). On the benchmark's clouds (``bench/reconstruct.py``) the quadratic
        refit lowered the Chamfer distance by about 8% on noisy clouds against plain jets over
        1.5 times the neighbours, and the cubic one on clean clouds brought it from 1.088 to
        1.062 times the true normals' (see the module notes). None (default) refits when `normals` is None (the normals
        are then `dipole_rs.orient`'s own) and uses given normals as they are; pass True for
        normals from `dipole_rs.orient` (the CLI's ``--mesh`` does), False to keep estimated
        directions as they are.
    orient_options : dict, optional
        Keyword arguments for `dipole_rs.orient` when `normals` is None (``k``, ``network``);
        ``turn_normals`` is False unless given (the directions are refitted here).
    denoise : bool, optional
        Move the points onto a smooth surface before Poisson (`denoise_points`: each onto its
        quadratic jet over its `refit_k` nearest neighbours on its side, each weighted by
        ``exp(-(angle / 25 degrees)^2)`` for the angle between its normal, the one Poisson
        gets, and the point's) and pick the default screening weight from the noise left in
        them. None (default) does it on a noisy cloud (as `refit_k` judges it:
        `dipole_rs.auto_k` above its clean value, or `noise_in_spacings` at least 0.15) and not
        on a clean one, whatever the normals' origin (given, refitted or oriented here); True
        or False forces it. On the benchmark's
        noisy clouds it lowered the Chamfer distance by about 10% with dipole-rs's normals and
        7% with the true ones (see the module notes).

    Returns
    -------
    trimesh.Trimesh
        Vertices ``(m, 3)`` float64 in the input's coordinates, faces ``(f, 3)`` int64 wound
        so that face normals point the way the input normals do (outward). The Poisson
        density of each vertex is in ``mesh.vertex_attributes["poisson_density"]``
        (``(m,)`` float64); the depth and screening weight used are in
        ``mesh.metadata["poisson_depth"]`` and ``mesh.metadata["poisson_point_weight"]`` (the
        trim in ``mesh.metadata["poisson_trim"]``), the
        neighbours, jet degree and agreement (cosine) the normals Poisson got were refitted
        with in ``mesh.metadata["refit_k"]``, ``mesh.metadata["refit_degree"]`` and
        ``mesh.metadata["refit_agreement"]`` (None: not refitted), the neighbours the points were denoised with in
        ``mesh.metadata["denoise_k"]`` (None: not denoised). Pieces of the cloud that lie apart
        (`separate_pieces`) are meshed each in an octree of its own: their number in
        ``mesh.metadata["poisson_pieces"]``, their depths in
        ``mesh.metadata["poisson_piece_depths"]`` (``poisson_depth`` is the deepest), and why a
        piece gave no surface (it is left out; only when none does is it an error) in
        ``mesh.metadata["poisson_pieces_without_surface"]``.

    Raises
    ------
    ImportError
        PyMeshLab is not installed (``pip install "dipole-rs[mesh]"``).
    TypeError, ValueError
        Bad points, normals or options (the message names the argument).
    DipoleRsError
        Fewer than 3 points, all points coincide, or Poisson produced no surface (from any piece).

    Examples
    --------
    A sphere of 3000 points; the mesh is closed, outward and close to the unit sphere:

    >>> import numpy as np, dipole_rs
    >>> i = np.arange(3000) + 0.5
    >>> z = 1 - 2 * i / 3000
    >>> t = np.pi * (3 - 5 ** 0.5) * i
    >>> points = np.c_[np.sqrt(1 - z * z) * np.cos(t), np.sqrt(1 - z * z) * np.sin(t), z]
    >>> mesh = dipole_rs.reconstruct(points, points, depth=6)  # normals given: no orient call
    >>> bool(mesh.is_watertight), bool(mesh.volume > 0)
    (True, True)
    >>> radius = np.linalg.norm(mesh.vertices, axis=1)
    >>> bool(np.all(np.abs(radius - 1) < 0.02))
    True

    Without normals the cloud is oriented first (here: the network-free rule, for speed):

    >>> mesh = dipole_rs.reconstruct(points, orient_options={"network": False})
    >>> bool(mesh.volume > 0)
    True
    """
    from ._core import DipoleRsError

    points, normals = as_points_and_normals(points, normals)
    if depth is not None:
        depth = positive_int(depth, "depth", minimum=MIN_DEPTH, maximum=MAX_DEPTH)
    trim = 0.0 if trim is None else non_negative_float(trim, "trim")
    if point_weight is not None:
        point_weight = non_negative_float(point_weight, "point_weight")
    samples_per_node = non_negative_float(samples_per_node, "samples_per_node")
    if samples_per_node < 1:
        raise ValueError(f"samples_per_node must be >= 1, got {samples_per_node}")
    threads = 1 if threads is None else positive_int(threads, "threads", maximum=1024)
    refit_normals = _surface_options(normals, refit_normals, denoise, orient_options)
    if len(points) < 3:
        raise DipoleRsError(f"reconstruct needs at least 3 points, got {len(points)}")
    pymeshlab = _pymeshlab()  # before the (slower) orientation, so a missing extra fails fast
    # `samples` in the centred unit frame (see `_surface_inputs`), mapped back at the end.
    samples, normals, info, measured, (centre, scale), _ = _surface_inputs(
        points, normals, refit_normals, denoise, orient_options)
    if point_weight is None:
        # The points as given were measured already where the settings were chosen.
        point_weight = default_point_weight(samples) if measured is None else _point_weight_for_noise(measured)
    pieces = separate_pieces(samples)
    meshed, depths, failures = [], [], []
    for rows in pieces:
        piece_depth = default_depth(len(rows)) if depth is None else depth
        try:
            if len(pieces) == 1:
                meshed.append(_poisson(pymeshlab, samples, normals, piece_depth, point_weight, samples_per_node,
                                       threads, trim))
            else:
                # Each piece in its own unit frame: MeshLab's float32 keeps a small piece's detail.
                piece_centre, piece_scale = _unit_frame(samples[rows])
                if not piece_scale > 0:  # one position with several normals
                    raise DipoleRsError("all its points coincide")
                vertices, faces, density = _poisson(
                    pymeshlab, (samples[rows] - piece_centre) / piece_scale, normals[rows], piece_depth, point_weight,
                    samples_per_node, threads, trim)
                meshed.append((vertices * piece_scale + piece_centre, faces, density))
            depths.append(piece_depth)
        except DipoleRsError as exc:
            if len(pieces) == 1:
                raise
            failures.append(f"{len(rows)} points: {exc}")
    if not meshed:
        raise DipoleRsError(f"screened Poisson produced no surface from any of the {len(pieces)} pieces of the cloud "
                            f"({'; '.join(failures)})")
    offsets = np.cumsum([0] + [len(v) for v, _, _ in meshed[:-1]])
    vertices = np.concatenate([v for v, _, _ in meshed])
    faces = np.concatenate([f + o for (_, f, _), o in zip(meshed, offsets)])
    density = np.concatenate([d for _, _, d in meshed])
    depth = max(depths)

    import trimesh

    mesh = trimesh.Trimesh(vertices * scale + centre, faces, process=False)
    mesh.vertex_attributes["poisson_density"] = density
    mesh.metadata["poisson_depth"] = depth
    mesh.metadata["poisson_point_weight"] = point_weight
    mesh.metadata["poisson_trim"] = trim
    mesh.metadata["poisson_pieces"] = len(pieces)
    mesh.metadata["poisson_piece_depths"] = depths
    mesh.metadata["poisson_pieces_without_surface"] = failures
    mesh.metadata.update(info)
    return mesh


def _poisson(pymeshlab, samples, normals, depth, point_weight, samples_per_node, threads, trim):
    """Screened Poisson over (m, 3) samples in a unit frame, trimmed: ``(vertices, faces,
    density)``; DipoleRsError where it gives no surface or the trim leaves none."""
    from ._core import DipoleRsError

    mesh_set = pymeshlab.MeshSet()
    mesh_set.add_mesh(pymeshlab.Mesh(vertex_matrix=samples, v_normals_matrix=normals))
    try:
        mesh_set.generate_surface_reconstruction_screened_poisson(
            depth=depth, pointweight=point_weight, samplespernode=samples_per_node,
            threads=threads, preclean=True,
        )
    except pymeshlab.PyMeshLabException as exc:
        raise DipoleRsError(f"screened Poisson reconstruction failed: {exc}") from None
    result = mesh_set.current_mesh()
    vertices = np.asarray(result.vertex_matrix(), dtype=np.float64)
    faces = np.asarray(result.face_matrix(), dtype=np.int64)
    density = (np.asarray(result.vertex_scalar_array(), dtype=np.float64)
               if result.has_vertex_scalar() else np.zeros(len(vertices)))
    if len(faces) == 0:
        raise DipoleRsError(f"screened Poisson produced no surface from {len(samples)} points (depth {depth})")
    if trim > 0:
        vertices, faces, density = _trim(vertices, faces, density, trim)
        if len(faces) == 0:
            raise DipoleRsError(
                f"trimming at {trim} levels below the median density removed the whole surface; {TRIM_ADVICE}"
            )
    return vertices, faces, density


#: `separate_pieces` cuts a piece in two only where each side holds at least this many points
#: (fewer far from the rest are `dipole_rs.artefacts.far_apart`'s, and left out of the surface).
PIECE_MIN_POINTS = 20


def separate_pieces(points):
    """The pieces of a cloud that lie apart, each to be reconstructed in an octree of its own:
    a list of (m_i, ) int64 row indices (ascending; one piece, every row, where none do).

    Poisson's octree spans the bounding box of what it is given, so a cloud of objects far
    apart gives each of them the cells of the whole: two spheres of 5000 points 30 radii apart
    came out in 2044 vertices, ten times farther from the spheres than either alone (15966
    vertices), 100 radii apart in 220, 1000 apart in 12. A piece is cut in two at the widest
    empty slab across it along an axis that is wider than the longest side of the smaller part's
    bounding box, where both parts hold at least `PIECE_MIN_POINTS` points; the parts are cut
    again the same way. A small object far away is as ruinous as a large one: a cow of 10k
    points with a ball of 50-300 points 30 or 300 of its sizes away came out 80-330 times
    farther from the cow than alone (Chamfer 28-112 against 0.345 thousandths of its
    diagonal), 3 sizes away 3 times farther; now as alone. A connected surface has no empty slab wider than its spacing,
    so it stays one piece; points far from the bulk (`dipole_rs.artefacts.far_apart`) are left
    out before this.

    Parameters
    ----------
    points : (n, 3) array_like of float

    Returns
    -------
    list of (m_i,) int64

    Examples
    --------
    >>> import numpy as np
    >>> from dipole_rs.reconstruct import separate_pieces
    >>> ball = np.random.default_rng(0).normal(size=(500, 3))
    >>> [len(rows) for rows in separate_pieces(np.vstack([ball, ball + [40.0, 0, 0]]))]
    [500, 500]
    >>> len(separate_pieces(np.vstack([ball, ball + [3.0, 0, 0]])))  # overlapping: one
    1
    """
    points = as_rows(points, "points")
    pending, pieces = [np.arange(len(points))], []
    while pending:
        rows = pending.pop()
        cut = _widest_cut(points[rows])
        if cut is None:
            pieces.append(rows)
        else:
            axis, at = cut
            below = points[rows, axis] <= at
            pending += [rows[~below], rows[below]]
    return sorted(pieces, key=lambda rows: rows[0])


def _widest_cut(points):
    """``(axis, coordinate)`` of `separate_pieces`' cut of (m, 3) `points` (the parts: the
    points at or below the coordinate along the axis, and the rest), or None."""
    m = len(points)
    least = PIECE_MIN_POINTS
    if m < 2 * least:
        return None
    best = None
    for axis in range(3):
        order = np.argsort(points[:, axis], kind="stable")
        ordered = points[order]
        # Bounding boxes of the first i + 1 points in this order and of the others.
        below = (np.maximum.accumulate(ordered) - np.minimum.accumulate(ordered)).max(axis=1)
        above = (np.maximum.accumulate(ordered[::-1]) - np.minimum.accumulate(ordered[::-1])).max(axis=1)[::-1]
        at = np.arange(least - 1, m - least)  # the last point below the cut
        gap = ordered[at + 1, axis] - ordered[at, axis]
        smaller = np.minimum(below[at], above[at + 1])
        wide = np.flatnonzero(gap > smaller)
        if len(wide):
            i = wide[np.argmax(gap[wide])]
            if best is None or gap[i] > best[0]:
                best = (gap[i], axis, ordered[at[i], axis])
    return None if best is None else best[1:]


def poisson_inputs(points, normals=None, *, refit_normals=None, denoise=None, orient_options=None):
    """The samples and normals `reconstruct` hands screened Poisson, for a Poisson of your own.

    The same steps as `reconstruct` up to Poisson: the cloud is oriented when `normals` is
    None, the normals refitted (`refit_directions`) and the points denoised (`denoise_points`)
    where `reconstruct` would do it, with the same neighbours, degrees and cuts. Feed the
    result to another implementation (Open3D's ``create_from_point_cloud_poisson``, say) to
    get what dipole-rs's surfaces are built from (`reconstruct` meshes the pieces of them that
    `separate_pieces` finds each on its own).

    Parameters
    ----------
    points : (n, 3) array_like of float
        The cloud (or an Open3D / trimesh object, as for `reconstruct`).
    normals : (n, 3) array_like of float, optional
        Oriented normals; None (default) orients the cloud first.
    refit_normals, denoise, orient_options
        As for `reconstruct`.

    Returns
    -------
    samples : (m, 3) float64
        The points Poisson gets, in the input's coordinates: the input's own, or moved onto
        their jets where the cloud is denoised; ``m <= n``: points far from the rest
        (`dipole_rs.artefacts.far_apart`) and exact copies (the same point and normal) are left out.
    normals : (m, 3) float64
        Their unit normals, outward (refitted or as given).
    info : dict
        ``refit_k``, ``refit_degree``, ``refit_agreement`` and ``denoise_k`` as in
        `reconstruct`'s ``mesh.metadata`` (None where a step did not run), ``rows``:
        ``(m,)`` int64, the input rows of the samples (ascending), and ``pieces``: the pieces of
        the samples that lie apart (`separate_pieces`, rows of `samples`), which `reconstruct`
        meshes each in an octree of its own.

    Raises
    ------
    TypeError, ValueError
        Bad points, normals or options (the message names the argument).
    DipoleRsError
        Fewer than 3 points, or all points coincide.

    Examples
    --------
    A noisy sphere with its true normals: denoised (the noise measure finds it noisy), the
    normals as given:

    >>> import numpy as np
    >>> from dipole_rs.reconstruct import poisson_inputs
    >>> i = np.arange(3000) + 0.5
    >>> z = 1 - 2 * i / 3000
    >>> t = np.pi * (3 - 5 ** 0.5) * i
    >>> unit = np.c_[np.sqrt(1 - z * z) * np.cos(t), np.sqrt(1 - z * z) * np.sin(t), z]
    >>> points = unit * (1 + 0.03 * np.random.default_rng(0).standard_normal(3000))[:, None]
    >>> samples, normals, info = poisson_inputs(points, unit)
    >>> info["denoise_k"] is not None, info["refit_k"] is None
    (True, True)
    >>> def off(p):
    ...     return float(np.abs(np.linalg.norm(p, axis=1) - 1).mean())
    >>> off(samples) < 0.5 * off(points)  # nearer the sphere than the points were
    True
    """
    from ._core import DipoleRsError

    points, normals = as_points_and_normals(points, normals)
    refit_normals = _surface_options(normals, refit_normals, denoise, orient_options)
    if len(points) < 3:
        raise DipoleRsError(f"poisson_inputs needs at least 3 points, got {len(points)}")
    samples, normals, info, _, (centre, scale), rows = _surface_inputs(points, normals, refit_normals, denoise,
                                                                       orient_options)
    info["rows"] = np.arange(len(points)) if rows is None else rows
    info["pieces"] = separate_pieces(samples)
    return samples * scale + centre, normals, info


def _surface_options(normals, refit_normals, denoise, orient_options):
    """Checks `reconstruct`'s options for the surface's inputs; returns `refit_normals` with
    None resolved (refit when the normals are to be oriented here)."""
    if orient_options is not None and not isinstance(orient_options, dict):
        raise TypeError(f"orient_options must be a dict of dipole_rs.orient arguments, got {orient_options!r:.60}")
    if refit_normals is not None and not isinstance(refit_normals, (bool, np.bool_)):
        raise TypeError(f"refit_normals must be True, False or None, got {refit_normals!r:.60}")
    if denoise is not None and not isinstance(denoise, (bool, np.bool_)):
        raise TypeError(f"denoise must be True, False or None, got {denoise!r:.60}")
    if orient_options and normals is not None:
        raise ValueError("orient_options is only used when normals is None (the cloud is oriented first)")
    return normals is None if refit_normals is None else bool(refit_normals)


def _surface_inputs(points, normals, refit_normals, denoise, orient_options):
    """What Poisson gets, for validated points (at least 3) and options: ``(samples, normals,
    info, measured, (centre, scale))``, the samples in the centred unit frame ``(x - centre) /
    scale``, `info` the metadata of the refit and the denoising, `measured` the noise of the
    samples in spacings where it was measured already (else None)."""
    from ._core import DipoleRsError

    if normals is None:
        from .pipeline import orient

        # Signs only (the directions are refitted for the surface): the normals that orient
        # turns to the winding number's slope made the bench's meshes worse (mean ratio to the
        # true normals' 1.1144 -> 1.1155, Open3D's better on 2 noisy clouds instead of 1).
        normals = orient(points, **{"turn_normals": False, **(orient_options or {})})
    normals = unit_rows(normals, len(points))
    rows = _surface_rows(points, normals)
    if rows is not None:
        if len(rows) < 3:
            raise DipoleRsError(f"the surface needs at least 3 distinct points near each other, got {len(rows)} "
                                f"(of {len(points)}: the others copy them exactly or lie far from them)")
        points, normals = points[rows], normals[rows]

    # MeshLab stores coordinates in float32: work in a centred unit frame so that a scan far
    # from the origin (say at 1e6 m) keeps its detail, and map the result back in float64. The
    # fits work in it too: at 1e200 their squared distances overflow, at 1e-200 they vanish.
    centre, scale = _unit_frame(points)
    if not scale > 0:
        raise DipoleRsError("all points coincide: there is no surface to reconstruct")
    points = (points - centre) / scale
    settings = _refit_settings(points) if refit_normals or denoise is not False else None
    surface_k, surface_degree = settings[:2] if refit_normals else (None, None)
    denoise_k = settings[0] if (settings[2] if denoise is None else denoise) else None
    weighing = normals  # the normals the denoising weighs its neighbours by
    surface_agreement = None
    if surface_k is not None:
        if settings[2] and settings[3] is None:
            # The wider cut's test needs the noise: measured once, the screening weight reuses it.
            settings = (*settings[:3], noise_in_spacings(points))
        surface_agreement = _surface_agreement(*settings[2:])
        # The denoising weighs by the 32-degree refit, whatever cut Poisson's normals get.
        if denoise_k is not None or surface_agreement == REFIT_AGREEMENT:
            weighing = _fit_jets(points, normals, surface_k, REFIT_AGREEMENT, surface_degree, feet=False,
                                 plane_test=REFIT_PLANE_F)
        normals = weighing if surface_agreement == REFIT_AGREEMENT else _fit_jets(
            points, normals, surface_k, surface_agreement, surface_degree, feet=False, plane_test=REFIT_PLANE_F)
    samples = points if denoise_k is None else _fit_jets(points, weighing, denoise_k, DENOISE_AGREEMENT, 2, feet=True,
                                                          angle_scale=DENOISE_ANGLE_SCALE)
    measured = settings[3] if settings is not None and samples is points else None
    info = {"refit_k": surface_k, "refit_degree": surface_degree, "refit_agreement": surface_agreement,
            "denoise_k": denoise_k}
    return samples, normals, info, measured, (centre, scale), rows


def _surface_rows(points, normals):
    """Indices (ascending) of the rows that give the surface, or None for all: points far from
    the rest (`dipole_rs.artefacts.far_apart`) support no surface, and one of them stretched
    Poisson's octree over itself (a sphere of 5000 points and one point 1000 radii away: 6
    vertices); exact copies (the same point and normal) only crowd the fits' neighbourhoods."""
    from .artefacts import distinct_rows, far_apart

    far = far_apart(points)
    rows = np.arange(len(points)) if far is None else np.flatnonzero(~far)
    copies = distinct_rows(points[rows], normals[rows])
    if copies is not None:
        rows = rows[copies[0]]
    return None if len(rows) == len(points) else rows


def _unit_frame(points):
    """``(centre (3,), scale)`` of the centred unit frame ``(x - centre) / scale`` of (n, 3)
    points: the bounding box's centre and half its largest extent (0 where all coincide)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    return (lo + hi) / 2, float(np.max(hi - lo)) / 2


def _trim(vertices, faces, density, levels):
    """Drop vertices more than ``levels`` below the median density, the faces that use them
    and any vertex left unreferenced; indices are renumbered in order."""
    keep_vertex = density >= np.median(density) - levels
    faces = faces[keep_vertex[faces].all(axis=1)]
    used = np.zeros(len(vertices), dtype=bool)
    used[faces.ravel()] = True
    new_index = np.cumsum(used) - 1
    return vertices[used], new_index[faces], density[used]
