// Test driver: reads a .ksdb with KsAprDatabase, runs KsAprRetrieval and PoseConversion, prints JSON.
//   mono KsAprCheck.exe DB.ksdb QUERIES.txt   (QUERIES: "x y z qw qx qy qz" per line)
using System;
using System.Globalization;
using System.IO;
using System.Linq;
using System.Text;
using KsApr;

static class KsAprCheck
{
    static string F(float v) { return v.ToString("R", CultureInfo.InvariantCulture); }
    static string D(double v) { return v.ToString("R", CultureInfo.InvariantCulture); }
    static string Arr(float[] a) { return "[" + string.Join(",", a.Select(F)) + "]"; }
    static string ArrD(double[] a) { return "[" + string.Join(",", a.Select(D)) + "]"; }
    static string Sha(byte[] b)
    {
        using (var h = System.Security.Cryptography.SHA256.Create())
            return string.Concat(h.ComputeHash(b).Select(x => x.ToString("x2")));
    }

    static int Main(string[] args)
    {
        KsAprDatabase db;
        try { db = KsAprDatabase.Load(File.ReadAllBytes(args[0])); }
        catch (KsAprFormatException e) { Console.WriteLine("{\"error\": \"" + e.Message.Replace("\"", "'") + "\"}"); return 3; }
        try { return Run(db, args); }
        catch (KsAprFormatException e) { Console.WriteLine("{\"error\": \"" + e.Kind + ": " + e.Message.Replace("\"", "'") + "\"}"); return 3; }
    }

    static int Run(KsAprDatabase db, string[] args)
    {
        var sb = new StringBuilder("{");
        sb.Append("\"count\":" + db.Count + ",");
        sb.Append("\"names\":[" + string.Join(",", db.Names.Select(n => "\"" + n + "\"")) + "],");
        sb.Append("\"positions\":" + Arr(db.Positions) + ",\"rotations\":" + Arr(db.Rotations) + ",");
        sb.Append("\"d_th\":" + D(db.DTh) + ",\"gamma\":" + db.Gamma + ",\"ratio\":" + D(db.Ratio) + ",");
        sb.Append("\"camera_axes\":\"" + db.CameraAxes + "\",\"encoding\":\"" + db.Encoding + "\",");
        sb.Append("\"image_sha256\":[" + string.Join(",", Enumerable.Range(0, db.Count).Select(i => "\"" + Sha(db.ImageBytes(i)) + "\"")) + "],");
        sb.Append("\"descriptor_sha256\":[" + string.Join(",", Enumerable.Range(0, db.Count).Select(i => "\"" + (db.HasFeatures ? Sha(db.Descriptors(i)) : "") + "\"")) + "],");
        sb.Append("\"keypoints0\":" + (db.HasFeatures ? Arr(db.Keypoints(0)) : "[]") + ",");
        var retrieved = File.ReadAllLines(args[1]).Where(l => l.Trim().Length > 0).Select(l =>
        {
            double[] v = l.Split(' ').Select(s => double.Parse(s, CultureInfo.InvariantCulture)).ToArray();
            return KsAprRetrieval.Retrieve(db.Positions, db.Rotations, new[] { v[0], v[1], v[2] }, new[] { v[3], v[4], v[5], v[6] }, db.DTh);
        });
        sb.Append("\"retrieved\":[" + string.Join(",", retrieved) + "],");
        var conv = Enumerable.Range(0, db.Count).Select(i =>
        {
            double[] t = { db.Positions[3 * i], db.Positions[3 * i + 1], db.Positions[3 * i + 2] };
            double[] q = { db.Rotations[4 * i], db.Rotations[4 * i + 1], db.Rotations[4 * i + 2], db.Rotations[4 * i + 3] };
            PoseConversion.DatasetToUnity(t, q, db.CameraAxes, out double[] p, out double[] r);
            return "[" + ArrD(p) + "," + ArrD(r) + "]";
        });
        sb.Append("\"unity\":[" + string.Join(",", conv) + "]}");
        Console.WriteLine(sb.ToString());
        return 0;
    }
}
