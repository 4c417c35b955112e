// Body-fitted simplified DP unit cell (Asgari & Moresi 2012, Fig. 8a; FEM variant of Fig. 9).
// Square [0, L]^2 of ferrite (physical surface 1) with a centred square martensite
// inclusion (physical surface 2) of area fraction 23.24 %.  Periodic mesh: the right
// edge copies the left one and the top edge the bottom one, so periodic RVE boundary
// conditions find matching node pairs.  Parameters (gmsh -setnumber NAME VALUE, or
// gmsh.parser.setNumber before gmsh.open):
//   L  side of the cell, h  target element size, quad  1 = quadrilaterals only.
DefineConstant[ L = 1.0, h = 0.1, quad = 0 ];

f = 0.2324;            // martensite area fraction
a = Sqrt(f) * L;       // inclusion side
lo = 0.5 * (L - a);
hi = 0.5 * (L + a);

// outer square (the inclusion is interior)
Point(1) = {0, 0, 0, h};
Point(2) = {L, 0, 0, h};
Point(3) = {L, L, 0, h};
Point(4) = {0, L, 0, h};
Line(1) = {1, 2};   // bottom
Line(2) = {2, 3};   // right
Line(3) = {4, 3};   // top (same orientation as bottom)
Line(4) = {1, 4};   // left (same orientation as right)

Point(5) = {lo, lo, 0, h};
Point(6) = {hi, lo, 0, h};
Point(7) = {hi, hi, 0, h};
Point(8) = {lo, hi, 0, h};
Line(5) = {5, 6};
Line(6) = {6, 7};
Line(7) = {7, 8};
Line(8) = {8, 5};

Curve Loop(1) = {1, 2, -3, -4};
Curve Loop(2) = {5, 6, 7, 8};
Plane Surface(1) = {1, 2};   // ferrite matrix
Plane Surface(2) = {2};      // martensite

Periodic Curve {2} = {4} Translate {L, 0, 0};
Periodic Curve {3} = {1} Translate {0, L, 0};

Physical Surface("ferrite", 1) = {1};
Physical Surface("martensite", 2) = {2};

If (quad)
  // all quadrilaterals: recombine, then split every element (quads into 4, leftover
  // triangles into 3); the doubled size factor keeps the final size near h
  Mesh.Algorithm = 8;
  Mesh.MeshSizeFactor = 2;
  Recombine Surface {1, 2};
  Mesh.SubdivisionAlgorithm = 1;
EndIf
